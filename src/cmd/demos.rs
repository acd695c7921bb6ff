//! `mcr collect`, `mcr inspect` and `mcr replay`: demonstrations in the stand-in, on disk, and
//! checked against the stand-in again.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

use mcr::config::SimSetup;
use mcr::record::{self, EpisodeMeta, ImageFormat, Operator, RecordOptions, Recorder};
use mcr::robot::safety::{Horizon, SafetyFilter};
use mcr::sim::episode::{
    run_episode, Driver, EpisodeOutcome, EpisodeSpec, Expert, Playback, RecordSetup,
};
use mcr::sim::play::{NoisyExpert, Play};
use mcr::sim::variation::Variation;
use mcr::sim::{Cell, Start, TaskKind};

use crate::cli::{
    CollectArgs, DatasetArgs, ExportArgs, ExportFormat, ImageStorage, InspectArgs, ReplayArgs,
};

/// Demos are recorded at the paper's control rate.
pub const CONTROL_RATE_HZ: f64 = 10.0;

/// The metadata of an episode of `task` in the stand-in described by `setup`.
pub fn episode_meta(
    setup: &SimSetup,
    task: TaskKind,
    start: Start,
    operator: Operator,
    start_ns: i64,
) -> anyhow::Result<EpisodeMeta> {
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
        calibration_sha256: record::calibration_sha256(&setup.calibration_files())
            .context("hashing the calibration files")?,
        started_unix_ns: start_ns,
        final_object_position_m: None,
        recording_errors: Vec::new(),
    })
}

pub fn collect(args: &CollectArgs) -> anyhow::Result<()> {
    let setup = SimSetup::load(&args.config)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let paths = collect_demos(&setup, args)?;
    println!("{} {} demos in {}", paths.len(), args.task, args.out.display());
    Ok(())
}

/// Record the scripted demos `args` asks for into `args.out`; returns the files kept.
fn collect_demos(setup: &SimSetup, args: &CollectArgs) -> anyhow::Result<Vec<PathBuf>> {
    let CollectArgs {
        task,
        episodes,
        first_seed,
        image,
        keep_failures,
        start: spread,
        segmentation,
        ..
    } = *args;
    let out = &args.out;
    let mut cell = Cell::new(task, &setup.camera, &setup.home)?;
    let filter =
        SafetyFilter::new(setup.limits.clone(), setup.workspace.clone(), Horizon::ONE_PERIOD);
    let options = record_options(image);
    let scene = mcr::view::CellLayout::new(&setup.workspace, &setup.camera);
    let views = super::EpisodeViews::new(&args.view, scene, episodes, None);
    let bar = super::progress_bar(
        u64::from(episodes),
        "collecting {msg} demos {bar:30} {pos}/{len} {elapsed}",
    );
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
            gripper: setup.config.gripper.clone(),
            view: views.open(&format!("{task}_{seed:05}"))?,
        };
        let mut expert = Expert { period_s: spec.period_s };
        let recording =
            Recording { segmentation, ..scripted(setup, task, spec.start, &path, &options)? };
        let recorded = record_episode(
            setup,
            &mut cell,
            &spec,
            Driver::Scripted(&mut expert),
            &filter,
            recording,
        );
        super::end_episode_view(spec.view, recorded.as_ref().map(|o| o.success));
        let outcome = recorded?;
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
    /// With a segmentation mask per frame.
    pub segmentation: bool,
}

/// Run one in-process episode of `cell`'s task with `driver` and record it as `recording` says.
pub fn record_episode(
    setup: &SimSetup,
    cell: &mut Cell,
    spec: &EpisodeSpec,
    driver: Driver<'_>,
    filter: &SafetyFilter,
    recording: Recording,
) -> anyhow::Result<EpisodeOutcome> {
    let Recording { path, options, mut meta, segmentation } = recording;
    let recorder = Recorder::start(path, &meta, options.clone())?;
    let rec = RecordSetup {
        recorder: recorder.handle(),
        camera: &setup.camera,
        segmentation,
        start_ns: meta.started_unix_ns,
    };
    let outcome = run_episode(cell, spec, driver, filter, Some(&rec))?;
    drop(rec);
    meta.success = Some(outcome.success);
    let p = outcome.final_object_position;
    meta.final_object_position_m = Some([p.x, p.y, p.z]);
    let summary = recorder.finish(&meta)?;
    if !summary.errors.is_empty() {
        bail!(
            "{}: the episode is incomplete ({}); training would refuse it",
            path.display(),
            summary.errors.join("; ")
        );
    }
    Ok(outcome)
}

/// A scripted episode's recording into `path`.
fn scripted<'a>(
    setup: &SimSetup,
    task: TaskKind,
    start: Start,
    path: &'a Path,
    options: &'a RecordOptions,
) -> anyhow::Result<Recording<'a>> {
    Ok(Recording {
        path,
        options,
        meta: episode_meta(setup, task, start, Operator::Scripted, mcr::wire::wall_ns())?,
        segmentation: false,
    })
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

/// Steps over the dataset.json entries.
fn entry_steps(entries: &[serde_json::Value]) -> u64 {
    entries.iter().filter_map(|e| e["steps"].as_u64()).sum()
}

/// The entries of `args.out/dataset.json` that `--resume` keeps: the episodes before the first
/// one missing (each episode's file is renamed into place only once whole). Without `--resume`
/// a folder that already holds a dataset is refused rather than overwritten.
fn recorded_so_far(args: &DatasetArgs) -> anyhow::Result<Vec<serde_json::Value>> {
    let manifest_path = args.out.join("dataset.json");
    let text = match std::fs::read_to_string(&manifest_path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", manifest_path.display())),
    };
    let manifest: serde_json::Value = serde_json::from_str(&text).with_context(|| {
        format!("{} is not JSON; move it away to start afresh", manifest_path.display())
    })?;
    let episodes = manifest["episodes"].as_array().cloned().unwrap_or_default();
    if !args.resume {
        bail!("{} already holds a dataset of {} episodes; pass --resume to continue it (same --first-seed), or choose another --out", args.out.display(), episodes.len());
    }
    if manifest["first_seed"].as_u64() != Some(args.first_seed) {
        bail!(
            "{} was recorded from seed {}, not --first-seed {}; resume with its own first seed",
            manifest_path.display(),
            manifest["first_seed"],
            args.first_seed
        );
    }
    let whole = episodes
        .into_iter()
        .enumerate()
        .take_while(|(i, e)| {
            e["seed"].as_u64() == Some(args.first_seed + *i as u64)
                && e["file"].as_str().is_some_and(|f| args.out.join(f).is_file())
        })
        .map(|(_, e)| e)
        .collect();
    Ok(whole)
}

/// `mcr dataset`: robot data for pre-training, recorded as demos are.
pub fn dataset(args: &DatasetArgs) -> anyhow::Result<()> {
    if args.first_seed < FIRST_DATASET_SEED {
        bail!("--first-seed {} overlaps the seeds of evaluation (0…) and demos (1000…); start at {FIRST_DATASET_SEED} or above", args.first_seed);
    }
    let setup = SimSetup::load(&args.config)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let filter =
        SafetyFilter::new(setup.limits.clone(), setup.workspace.clone(), Horizon::ONE_PERIOD);
    let options = record_options(args.image);
    let period_s = 1.0 / CONTROL_RATE_HZ;
    let bar = super::progress_bar(
        u64::from(args.episodes),
        "recording pre-training data {bar:30} {pos}/{len} episodes, {elapsed} (ETA {eta}) {msg}",
    );
    let mut entries = recorded_so_far(args)?;
    let first = entries.len() as u32;
    if first > 0 {
        tracing::info!(
            "{}: {first} episodes recorded before; recording from episode {first} (seed {})",
            args.out.display(),
            args.first_seed + u64::from(first)
        );
    }
    bar.set_position(u64::from(first));
    let started = std::time::Instant::now();
    for i in first..args.episodes {
        let seed = args.first_seed + u64::from(i);
        let (task, collection) = dataset_plan(i);
        let mut cell = Cell::varied(task, &setup.camera, &setup.home, &Variation::draw(seed))?;
        let name = format!("{}_{task}_{seed:05}.mcap", collection.name());
        let path = args.out.join(&name);
        let (max_steps, mut script): (usize, Box<dyn mcr::sim::episode::Script>) = match collection
        {
            Collection::Expert => {
                ((task.time_limit_s() * CONTROL_RATE_HZ) as usize, Box::new(Expert { period_s }))
            }
            Collection::Noisy => (
                (task.time_limit_s() * CONTROL_RATE_HZ) as usize,
                Box::new(NoisyExpert::new(seed, period_s)),
            ),
            Collection::Play => (args.play_steps, Box::new(Play::new(seed, period_s))),
        };
        // An interrupted run's partial file of this episode: it is recorded again from its seed.
        let part = args.out.join(format!("{name}.part"));
        if args.resume && part.exists() {
            tracing::info!(
                "{}: left by the interrupted run; recording episode {i} again",
                part.display()
            );
            std::fs::remove_file(&part).with_context(|| format!("removing {}", part.display()))?;
        }
        // Frames at the control rate: the steps are what pre-training samples.
        let spec = EpisodeSpec {
            start: Start::seed(seed),
            period_s,
            max_steps,
            steps_after_success: 10,
            camera_rate_hz: CONTROL_RATE_HZ,
            gripper: setup.config.gripper.clone(),
            view: None,
        };
        let outcome = record_episode(
            &setup,
            &mut cell,
            &spec,
            Driver::Scripted(script.as_mut()),
            &filter,
            scripted(&setup, task, spec.start, &path, &options)?,
        )?;
        entries.push(serde_json::to_value(DatasetEntry {
            file: name,
            task,
            collection,
            seed,
            steps: outcome.steps,
            success: outcome.success,
        })?);
        let manifest = serde_json::json!({ "first_seed": args.first_seed, "control_rate_hz": CONTROL_RATE_HZ, "episodes": entries });
        // Beside and renamed into place: a kill mid-write leaves the last whole list to resume.
        let (list, part) = (args.out.join("dataset.json"), args.out.join("dataset.json.part"));
        std::fs::write(&part, serde_json::to_string_pretty(&manifest)?)
            .and_then(|()| std::fs::rename(&part, &list))
            .with_context(|| format!("writing {}", list.display()))?;
        bar.set_message(format!("{} steps", entry_steps(&entries)));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let steps = entry_steps(&entries);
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
    if mcr::lerobot::is_dataset(&args.path) {
        return inspect_lerobot(args);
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
        println!(
            "{}: {} episode, {:.1} s, {} steps, {success}",
            s.path.display(),
            s.task,
            s.duration_s,
            s.steps
        );
        for t in &s.topics {
            println!(
                "  {:<45} {:<32} {:>6} msgs {:>7.1} Hz   longest gap {:>6.3} s",
                t.topic, t.schema, t.count, t.rate_hz, t.max_gap_s
            );
        }
    }
    if summaries.len() > 1 {
        let ok = summaries.iter().filter(|s| s.success == Some(true)).count();
        let total: f64 = summaries.iter().map(|s| s.duration_s).sum();
        println!("{} episodes, {ok} successful, {:.1} s in all", summaries.len(), total);
    }
    Ok(())
}

/// A LeRobot dataset's metadata: what `mcr pretrain --data` and `mcr train --demos` would read.
fn inspect_lerobot(args: &InspectArgs) -> anyhow::Result<()> {
    let ds = mcr::lerobot::Dataset::open(&args.path)?;
    let frames: usize = ds.episodes().iter().map(|e| e.length).sum();
    let mut tasks: Vec<&str> =
        ds.episodes().iter().flat_map(|e| e.tasks.iter().map(String::as_str)).collect();
    tasks.sort_unstable();
    tasks.dedup();
    if args.json {
        let features: serde_json::Map<String, serde_json::Value> = ds
            .features()
            .iter()
            .map(|(k, f)| {
                (
                    k.clone(),
                    serde_json::json!({"dtype": f.dtype, "shape": f.shape, "names": f.names}),
                )
            })
            .collect();
        let summary = serde_json::json!({
            "path": args.path, "version": ds.version(), "fps": ds.fps(), "episodes": ds.episodes().len(),
            "frames": frames, "tasks": tasks, "features": features,
        });
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!(
        "{}: LeRobot dataset {}, {} episodes, {frames} frames at {} fps ({:.1} h), {} task(s)",
        args.path.display(),
        ds.version(),
        ds.episodes().len(),
        ds.fps(),
        frames as f64 / ds.fps() / 3600.0,
        tasks.len()
    );
    for (name, f) in ds.features() {
        let names = f.names.as_ref().map(|n| {
            let shown: Vec<&str> = n.iter().take(8).map(String::as_str).collect();
            format!("  [{}{}]", shown.join(", "), if n.len() > 8 { ", …" } else { "" })
        });
        println!("  {name:<45} {:<8} {:?}{}", f.dtype, f.shape, names.unwrap_or_default());
    }
    Ok(())
}

pub fn export(args: &ExportArgs) -> anyhow::Result<()> {
    let ExportFormat::Lerobot = args.format;
    let files = record::episode_files(&args.episodes)?;
    let bar =
        super::progress_bar(files.len() as u64, "exporting {bar:30} {pos}/{len} episodes {msg}");
    let options = mcr::lerobot::LerobotOptions {
        camera: args.camera.clone(),
        robot_type: args.robot_type.clone(),
    };
    let summary = mcr::lerobot::export_lerobot(&files, &args.out, &options, |done| {
        bar.set_message(
            done.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        );
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    println!(
        "{}: LeRobot dataset {} ({} episodes, {} frames at {} fps, tasks {}, {} data file{}{})",
        summary.out.display(),
        mcr::lerobot::CODEBASE_VERSION,
        summary.episodes,
        summary.frames,
        summary.fps,
        summary.tasks.join(", "),
        summary.data_files,
        if summary.data_files == 1 { "" } else { "s" },
        if summary.success_column {
            ", next.success"
        } else {
            "; no next.success: some episodes have no verdict"
        },
    );
    if summary.late_steps > 0 {
        println!("{} control steps came late (more than 1.5 periods after the one before); each keeps its row, 1/fps apart", summary.late_steps);
    }
    Ok(())
}

pub fn replay(args: &ReplayArgs) -> anyhow::Result<()> {
    let setup = SimSetup::load(&args.config)?;
    let episode = record::Episode::open(&args.episode)?;
    let meta = &episode.meta;
    let task: TaskKind = meta
        .task
        .parse()
        .map_err(|e: String| anyhow::anyhow!("{}: {e}", args.episode.display()))?;
    let Some(seed) = meta.seed else {
        bail!("{} has no seed: only stand-in episodes can be replayed", args.episode.display())
    };
    let start = Start::with_spread(seed, meta.start_spread)
        .map_err(|e| anyhow::anyhow!("{}: metadata: {e}", args.episode.display()))?;
    let actions: Vec<_> = episode.actions()?.into_iter().map(|(_, a)| a).collect();
    if actions.is_empty() {
        bail!("{} has zero steps (no actions on {})", args.episode.display(), record::ACTION_TOPIC);
    }
    let recorded_path = episode.flange_by_stamp()?;
    let mut cell = Cell::new(task, &setup.camera, &setup.home)?;
    // The recorded actions already passed this filter; passing them again changes nothing
    // unless the calibration changed since, and keeps the replay as safe as the recording.
    let filter =
        SafetyFilter::new(setup.limits.clone(), setup.workspace.clone(), Horizon::ONE_PERIOD);
    let period_s = 1.0 / meta.control_rate_hz;
    let spec = EpisodeSpec {
        start,
        period_s,
        max_steps: actions.len(),
        steps_after_success: usize::MAX,
        camera_rate_hz: setup.config.camera.rate_hz,
        gripper: setup.config.gripper.clone(),
        view: None,
    };
    let outcome = run_episode(
        &mut cell,
        &spec,
        Driver::Scripted(&mut Playback { actions: actions.into_iter() }),
        &filter,
        None,
    )?;
    let Some(path) =
        mcr::record::align_path(&outcome.ee_path, &recorded_path, (period_s * 1e9).round() as i64)
    else {
        bail!(
            "{}: too few joint states to compare the flange path with ({} recorded)",
            args.episode.display(),
            recorded_path.len()
        );
    };
    let path_error = path.error_m;
    let object_error = meta
        .final_object_position_m
        .map(|p| (nalgebra::Vector3::from(p) - outcome.final_object_position).norm());
    println!("replayed {} steps of {} (seed {seed})", outcome.steps, args.episode.display());
    println!("  success: recorded {:?}, replayed {}", meta.success, outcome.success);
    println!(
        "  flange path error: max {:.2} mm over {} steps (recorded joint states by stamp; the first action took effect {:.2} s into the recording)",
        path_error * 1e3,
        path.compared,
        path.first_action_s
    );
    if let Some(e) = object_error {
        println!("  final object position error: {:.2} mm", e * 1e3);
    }
    let matches = meta.success.is_none_or(|s| s == outcome.success)
        && path_error <= args.tolerance_m
        && object_error.is_none_or(|e| e <= args.tolerance_m);
    if !matches {
        bail!("the replay does not match the recording (tolerance {} m)", args.tolerance_m);
    }
    println!("  matches the recording");
    Ok(())
}
