//! `mcr export --format lerobot`: datasets that the `lerobot` package itself (in the venv) loads,
//! checked row by row against mcr's own reader of the episodes they came from.

use std::path::Path;

use mcr::msg::{Header, Image, JointState, Time};
use mcr::record::{Episode, ImageFormat, RecordOptions, Recorder, Sample};
use serde_json::Value;
use sha2::{Digest, Sha256};

use super::common::{mcr_err, mcr_ok, run_python, test_episode_meta};

/// Load `dataset` with LeRobot (tests/python/lerobot_load.py), writing the frames at `frames`
/// rows into `frames_dir`.
fn lerobot_load(dataset: &Path, frames_dir: &Path, frames: &[usize]) -> Value {
    let mut args = vec![
        dataset.to_str().expect("utf-8").to_owned(),
        frames_dir.to_str().expect("utf-8").to_owned(),
    ];
    args.extend(frames.iter().map(usize::to_string));
    serde_json::from_str(run_python("lerobot_load.py", &args).trim())
        .expect("lerobot_load prints JSON")
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().expect("array").iter().map(|x| x.as_f64().expect("number") as f32).collect()
}

fn path_str(p: &Path) -> &str {
    p.to_str().expect("utf-8")
}

/// Every row LeRobot gives against the steps mcr's reader gives for the same episodes.
fn assert_rows_match(theirs: &Value, episodes: &[Episode]) {
    let rows = theirs["rows"].as_array().expect("rows");
    let mut row = 0;
    for (e, episode) in episodes.iter().enumerate() {
        let steps = episode.steps().expect("steps");
        assert_eq!(
            theirs["episodes"][e]["length"].as_u64(),
            Some(steps.len() as u64),
            "episode {e}"
        );
        assert_eq!(theirs["episodes"][e]["from"].as_u64(), Some(row as u64));
        for (i, step) in steps.iter().enumerate() {
            let r = &rows[row];
            assert_eq!(
                (r["episode_index"].as_u64(), r["frame_index"].as_u64(), r["index"].as_u64()),
                (Some(e as u64), Some(i as u64), Some(row as u64))
            );
            // On the control-rate grid exactly, whatever the log times were.
            assert_eq!(
                r["timestamp"].as_f64().expect("timestamp") as f32,
                (i as f64 / 10.0) as f32,
                "row {row}"
            );
            assert_eq!(r["task"].as_str(), Some(episode.meta.task.as_str()));
            assert_eq!(
                floats(&r["state"]),
                step.proprio.to_vector().to_vec(),
                "state of row {row}"
            );
            assert_eq!(
                floats(&r["action"]),
                step.action.to_vector().to_vec(),
                "action of row {row}"
            );
            let last = i + 1 == steps.len();
            assert_eq!(r["done"].as_bool(), Some(last));
            if let Some(success) = episode.meta.success {
                assert_eq!(
                    r["success"].as_bool(),
                    Some(last && success),
                    "next.success of row {row}"
                );
            }
            row += 1;
        }
    }
    assert_eq!(rows.len(), row, "LeRobot has rows mcr's reader does not");
}

fn assert_stats_match(theirs: &Value, camera: &str) {
    for feature in ["observation.state", "action"] {
        for (stat, gap) in theirs["stats_gap"][feature].as_object().expect("gaps") {
            if stat != "count" {
                assert!(
                    gap.as_f64().expect("gap") < 1e-6,
                    "{feature} {stat} is {gap} from NumPy's"
                );
            }
        }
    }
    // Over the decoded pixels: PIL's JPEG decoder and mcr's round a few pixels differently.
    for (stat, gap) in theirs["stats_gap"][camera].as_object().expect("gaps") {
        let limit = if stat == "mean" || stat == "std" { 1e-4 } else { 1.0 / 255.0 + 1e-9 };
        assert!(
            stat == "count" || gap.as_f64().expect("gap") <= limit,
            "{camera} {stat} is {gap} from NumPy's"
        );
    }
}

#[test]
fn lerobot_loads_exported_demos_with_the_values_mcr_reads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let demos = dir.path().join("demos");
    mcr_ok(&[
        "collect",
        "--task",
        "lift",
        "--episodes",
        "2",
        "--keep-failures",
        "--out",
        path_str(&demos),
    ]);
    mcr_ok(&[
        "collect",
        "--task",
        "sweep",
        "--episodes",
        "1",
        "--keep-failures",
        "--image",
        "raw",
        "--out",
        path_str(&demos),
    ]);
    let out = dir.path().join("lerobot");
    let said = mcr_ok(&["export", "--format", "lerobot", path_str(&demos), path_str(&out)]);
    assert!(
        said.contains("3 episodes")
            && said.contains("at 10 fps")
            && said.contains("tasks lift, sweep"),
        "{said}"
    );

    let mut files: Vec<_> =
        std::fs::read_dir(&demos).expect("demos").map(|e| e.expect("entry").path()).collect();
    files.sort();
    let episodes: Vec<Episode> = files.iter().map(|f| Episode::open(f).expect("open")).collect();
    let lengths: Vec<usize> = episodes.iter().map(|e| e.steps().expect("steps").len()).collect();
    // The first frame of each episode, and the last of the last.
    let firsts = [0, lengths[0], lengths[0] + lengths[1]];
    let frames = [firsts[0], firsts[1], firsts[2], lengths.iter().sum::<usize>() - 1];
    let theirs = lerobot_load(&out, dir.path(), &frames);

    assert_eq!(
        (theirs["codebase_version"].as_str(), theirs["info_version"].as_str()),
        (Some("v3.0"), Some("v3.0")),
        "the version the installed lerobot reads"
    );
    assert_eq!((theirs["fps"].as_u64(), theirs["num_episodes"].as_u64()), (Some(10), Some(3)));
    assert_eq!(theirs["num_frames"].as_u64(), Some(lengths.iter().sum::<usize>() as u64));
    assert_eq!(theirs["camera"].as_str(), Some("observation.images.front"));
    assert_eq!(theirs["image_shape"], serde_json::json!([480, 640, 3]));
    assert_eq!(theirs["state_names"][15].as_str(), Some("gripper"));
    assert_eq!(theirs["action_names"][0].as_str(), Some("dx"));
    assert_eq!(theirs["episodes"][2]["source"].as_str(), Some("sweep_01000.mcap"));
    assert_eq!(theirs["episodes"][2]["seed"].as_u64(), Some(1000));
    assert_rows_match(&theirs, &episodes);
    assert_stats_match(&theirs, "observation.images.front");

    // The JPEG episodes' frames are the recorded bytes; the raw one's are PNG, decoded exactly.
    let sha: Vec<&str> = theirs["image_sha256"]
        .as_array()
        .expect("sha")
        .iter()
        .map(|s| s.as_str().expect("hex"))
        .collect();
    let mut row = 0;
    for episode in &episodes[..2] {
        let jpegs = episode.jpeg_frames().expect("jpegs");
        for step in episode.steps().expect("steps") {
            assert_eq!(
                sha[row],
                format!("{:x}", Sha256::digest(&jpegs[&step.image_log_ns])),
                "row {row} is not the recorded JPEG"
            );
            row += 1;
        }
    }
    for (k, &index) in frames.iter().enumerate() {
        let (episode, i) = if k < 3 { (k, 0) } else { (2, lengths[2] - 1) };
        let ours = &episodes[episode].steps().expect("steps")[i].image;
        let theirs = std::fs::read(dir.path().join(format!("{index}.rgb"))).expect("frame");
        assert_eq!(theirs.len(), ours.data.len());
        let diffs: Vec<u8> = theirs.iter().zip(&ours.data).map(|(a, b)| a.abs_diff(*b)).collect();
        let mean = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / diffs.len() as f64;
        let max = diffs.iter().copied().max().unwrap_or(0);
        if episode == 2 {
            assert_eq!(max, 0, "the raw episode's frame at row {index} must decode exactly");
        } else {
            // Two JPEG decoders (PIL's libjpeg, mcr's zune-jpeg) of the same bytes.
            assert!(
                mean < 0.5 && max <= 8,
                "frame at row {index}: mean difference {mean:.3}, max {max} levels"
            );
        }
    }
    // ACT-style action chunks across the grid, through a torch DataLoader.
    assert_eq!(theirs["chunk_batch"]["action"], serde_json::json!([4, 5, 7]));
    assert_eq!(theirs["chunk_batch"]["image"], serde_json::json!([4, 2, 3, 480, 640]));
    let steps = episodes[0].steps().expect("steps");
    for (k, action) in
        theirs["chunk_batch"]["first_actions"].as_array().expect("chunk").iter().enumerate()
    {
        assert_eq!(floats(action), steps[k].action.to_vector().to_vec(), "chunk action {k}");
    }
    // Nothing is written over an existing dataset.
    let again = mcr_err(&["export", path_str(&demos), path_str(&out)]);
    assert!(again.contains("not empty") && again.contains(path_str(&out)), "{again}");
}

/// Frames at 30 Hz, joints at 100 Hz and actions at 10 Hz with jittered log times, one control
/// step late by 150 ms; each frame is filled with its number (bgr8), each action's dx is its.
pub(super) fn jittery_episode(path: &Path, success: Option<bool>) -> Vec<i64> {
    let mut meta = test_episode_meta(10.0);
    let r = Recorder::start(
        path,
        &meta,
        RecordOptions { image_format: ImageFormat::Raw, ..RecordOptions::default() },
    )
    .expect("start");
    let (w, h) = (8u32, 6u32);
    let mut names: Vec<String> = mcr::spaces::JOINT_NAMES.iter().map(|s| (*s).to_owned()).collect();
    names.push(meta.gripper_joint.clone());
    let mut action_times = Vec::new();
    let mut t_action: i64 = 5_000_000;
    for k in 0..20i64 {
        action_times.push(t_action);
        t_action +=
            if k == 7 { 250_000_000 } else { 100_000_000 + ((k * 7919) % 21 - 10) * 1_000_000 };
    }
    let end = action_times[19];
    let (mut frame, mut joint, mut a) = (0i64, 0i64, 0usize);
    for t in (0..=end).step_by(1_000_000) {
        if t == frame * 33_000_000 {
            let v = frame as u8;
            let data: Vec<u8> = (0..w * h).flat_map(|_| [v, 200, 255 - v]).collect();
            let header = Header { stamp: Time::from_nanos(t), frame_id: "camera".into() };
            r.record(
                t,
                Sample::Image(Image {
                    header,
                    height: h,
                    width: w,
                    encoding: "bgr8".into(),
                    is_bigendian: 0,
                    step: w * 3,
                    data,
                }),
            );
            frame += 1;
        }
        if t == joint * 10_000_000 {
            let header = Header { stamp: Time::from_nanos(t), frame_id: String::new() };
            let position = vec![0.01 * joint as f64, -1.5, 1.5, -1.5, -1.5, 0.0, 0.0];
            r.record(
                t,
                Sample::Joints(JointState {
                    header,
                    name: names.clone(),
                    position,
                    velocity: vec![],
                    effort: vec![],
                }),
            );
            joint += 1;
        }
        if a < action_times.len() && t == action_times[a] {
            r.record(t, Sample::Action([1e-3 * a as f64, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
            a += 1;
        }
    }
    meta.success = success;
    r.finish(&meta).expect("finish");
    action_times
}

#[test]
fn jittered_and_late_control_steps_land_on_the_grid_and_bad_exports_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let demos = dir.path().join("demos");
    std::fs::create_dir(&demos).expect("mkdir");
    let times = jittery_episode(&demos.join("a.mcap"), Some(false));
    jittery_episode(&demos.join("b.mcap"), Some(true));
    let out = dir.path().join("set");
    let said = mcr_ok(&["export", path_str(&demos), path_str(&out), "--camera", "wrist"]);
    assert!(said.contains("2 control steps came late"), "one per episode: {said}");
    let rows: Vec<usize> = (0..40).collect();
    let theirs = lerobot_load(&out, dir.path(), &rows);
    let episodes: Vec<Episode> =
        ["a.mcap", "b.mcap"].iter().map(|f| Episode::open(&demos.join(f)).expect("open")).collect();
    assert_rows_match(&theirs, &episodes);
    assert_stats_match(&theirs, "observation.images.wrist");
    assert_eq!(
        theirs["num_frames"].as_u64(),
        Some(40),
        "every recorded action keeps its row, the late one too"
    );
    for (row, &t) in times.iter().enumerate() {
        let r = &theirs["rows"][row];
        assert_eq!(
            floats(&r["action"])[0],
            (1e-3 * row as f64) as f32,
            "row {row} holds action {row}"
        );
        // The newest frame at or before the action: frame n was logged at n × 33 ms.
        let n = (t / 33_000_000) as u8;
        let pixels = std::fs::read(dir.path().join(format!("{row}.rgb"))).expect("frame");
        assert_eq!(&pixels[..3], &[255 - n, 200, n], "row {row}: the frame before {t} ns, in RGB");
        let joint = (t / 10_000_000) as f32 * 0.01;
        assert!(
            (floats(&r["state"])[0] - joint).abs() < 1e-6,
            "row {row}: the joint state before {t} ns"
        );
    }
    assert_eq!(theirs["rows"][19]["success"].as_bool(), Some(false));
    assert_eq!(theirs["rows"][39]["success"].as_bool(), Some(true));

    // Refused, with the reason and the file: another rate, a camera name LeRobot cannot hold, no episodes.
    let mixed = dir.path().join("mixed");
    std::fs::create_dir(&mixed).expect("mkdir");
    std::fs::copy(demos.join("a.mcap"), mixed.join("a.mcap")).expect("copy");
    super::common::tiny_episode(&mixed.join("b.mcap"), 15.0, 8, 6, 3, true);
    let e = mcr_err(&["export", path_str(&mixed), path_str(&dir.path().join("m"))]);
    assert!(e.contains("b.mcap") && e.contains("15 Hz") && e.contains("a.mcap"), "{e}");
    let e = mcr_err(&[
        "export",
        path_str(&demos),
        path_str(&dir.path().join("c")),
        "--camera",
        "top/left",
    ]);
    assert!(e.contains("top/left"), "{e}");
    std::fs::write(mixed.join("b.mcap"), b"\x89MCAP0\r\ncut").expect("write");
    let e = mcr_err(&["export", path_str(&mixed), path_str(&dir.path().join("d"))]);
    assert!(e.contains("b.mcap"), "{e}");
    assert!(
        !dir.path().join("m").exists()
            && !dir.path().join("d").exists()
            && !dir.path().join("d.part").exists(),
        "a refused export leaves nothing behind"
    );
}
