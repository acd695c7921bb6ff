//! Episode files: recorded by mcr, decoded independently by the Python `mcap` reader with
//! `mcap-ros2-support`, replayed in the stand-in, recovered after `kill -9`, and refused with
//! named errors when they are not what they should be.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use mcr::record::{Episode, RecordOptions, Recorder, Sample};
use serde_json::Value;

use super::common::{mcr_err, mcr_ok, on_small_disk, run_python, test_episode_meta};

fn collect(dir: &Path, task: &str, episodes: &str, image: &str) {
    let out = dir.to_str().expect("utf-8 path");
    mcr_ok(&["collect", "--task", task, "--episodes", episodes, "--image", image, "--out", out]);
}

fn only_file(dir: &Path) -> PathBuf {
    let mut files: Vec<PathBuf> =
        std::fs::read_dir(dir).expect("dir").map(|e| e.expect("entry").path()).collect();
    files.sort();
    assert_eq!(files.len(), 1, "{files:?}");
    files.remove(0)
}

fn dump(path: &Path, stream: bool) -> Value {
    let p = path.to_str().expect("utf-8 path");
    let out = if stream {
        run_python("mcap_dump.py", &[p, "--stream"])
    } else {
        run_python("mcap_dump.py", &[p])
    };
    serde_json::from_str(out.trim()).expect("mcap_dump prints JSON")
}

#[test]
fn scripted_demo_decodes_independently_field_by_field_and_replays() {
    let dir = tempfile::tempdir().expect("tempdir");
    collect(dir.path(), "lift", "1", "raw");
    let file = only_file(dir.path());
    let ours = Episode::open(&file).expect("mcr reads its own file");
    let theirs = dump(&file, false);

    assert_eq!(theirs["profile"], "ros2");
    let meta = &theirs["metadata"]["mcr_episode"];
    assert_eq!(
        (
            meta["task"].as_str(),
            meta["success"].as_str(),
            meta["seed"].as_str(),
            meta["operator"].as_str()
        ),
        (Some("\"lift\""), Some("true"), Some("1000"), Some("\"scripted\""))
    );
    let summary = ours.summary();
    assert_eq!(summary.topics.len(), 6, "{:?}", summary.topics);
    for t in &summary.topics {
        let py = &theirs["topics"][&t.topic];
        assert_eq!(py["count"].as_u64(), Some(t.count as u64), "{} count", t.topic);
        assert_eq!(py["schema"].as_str(), Some(t.schema.as_str()));
        assert_eq!(
            (py["schema_encoding"].as_str(), py["message_encoding"].as_str(), py["qos"].as_bool()),
            (Some("ros2msg"), Some("cdr"), Some(true)),
            "{}",
            t.topic
        );
    }
    // Joint states: UR names, 500 Hz, the same values either way.
    let js = &theirs["topics"]["/joint_states"];
    assert_eq!(js["samples"][0]["name"][0], "shoulder_pan_joint");
    assert_eq!(js["samples"][0]["name"][6], "robotiq_85_left_knuckle_joint");
    let times: Vec<u64> = js["log_times"]
        .as_array()
        .expect("times")
        .iter()
        .map(|t| t.as_u64().expect("u64"))
        .collect();
    assert!(times.windows(2).all(|w| w[1] - w[0] == 2_000_000), "joint states are not every 2 ms");
    // Actions: every one, as mcr reads them.
    let actions = ours.actions().expect("actions");
    let py_actions = theirs["topics"]["/mcr/action"]["samples"].as_array().expect("action samples");
    assert_eq!(py_actions.len(), actions.len());
    for ((_, a), p) in actions.iter().zip(py_actions) {
        let v: Vec<f64> =
            p["data"].as_array().expect("data").iter().map(|x| x.as_f64().expect("f64")).collect();
        assert_eq!(v, a.to_array());
        assert_eq!(p["label"], "dx,dy,dz,drx,dry,drz,gripper");
    }
    assert!(actions.iter().any(|(_, a)| a.gripper > 0.5), "the demo closes the gripper");
    // Images and the flange pose decode to what mcr wrote.
    let img = &theirs["topics"]["/camera/camera/color/image_raw"]["samples"][0];
    assert_eq!(
        (img["encoding"].as_str(), img["width"].as_u64(), img["frame_id"].as_str()),
        (Some("rgb8"), Some(640), Some("camera_color_optical_frame"))
    );
    let steps = ours.steps().expect("steps");
    assert_eq!(steps.len(), actions.len());
    let mean = steps[0].image.data.iter().map(|&b| f64::from(b)).sum::<f64>()
        / steps[0].image.data.len() as f64;
    assert!(
        (mean - img["mean"].as_f64().expect("mean")).abs() < 1e-9,
        "first frame mean {mean} vs {}",
        img["mean"]
    );
    let pose = &theirs["topics"]["/mcr/ee_pose"]["samples"][0]["position"];
    let p0 = steps[0].proprio.ee_position_m;
    assert!(
        (p0.x - pose[0].as_f64().expect("x")).abs() < 1e-9
            && (p0.z - pose[2].as_f64().expect("z")).abs() < 1e-9
    );

    // Open-loop replay from the recorded seed lands where the recording did.
    let out = mcr_ok(&["replay", file.to_str().expect("utf-8")]);
    assert!(out.contains("matches the recording") && out.contains("replayed true"), "{out}");
}

#[test]
fn jpeg_episodes_decode_in_python_and_mcr_alike() {
    let dir = tempfile::tempdir().expect("tempdir");
    collect(dir.path(), "rearrange", "1", "jpeg");
    let file = only_file(dir.path());
    let theirs = dump(&file, false);
    let img = &theirs["topics"]["/camera/camera/color/image_raw/compressed"]["samples"][0];
    assert_eq!(img["shape"], serde_json::json!([480, 640, 3]));
    let steps = Episode::open(&file).expect("opens").steps().expect("steps");
    let mean = steps[0].image.data.iter().map(|&b| f64::from(b)).sum::<f64>()
        / steps[0].image.data.len() as f64;
    // Two JPEG decoders (PIL, image-rs) may differ by a level here and there.
    assert!(
        (mean - img["mean"].as_f64().expect("mean")).abs() < 0.5,
        "mcr {mean} vs PIL {}",
        img["mean"]
    );
}

#[test]
fn kill_9_mid_recording_loses_at_most_the_open_chunk_and_recover_rebuilds_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut child = Command::new(env!("CARGO_BIN_EXE_mcr"))
        .args(["collect", "--task", "sweep", "--episodes", "50", "--image", "raw", "--out"])
        .arg(dir.path())
        .env("RUST_LOG", "mcr=warn")
        .spawn()
        .expect("mcr collect starts");
    // Wait for the first episode to finish and the second to be well under way.
    let started = std::time::Instant::now();
    while std::fs::read_dir(dir.path()).map(|d| d.count()).unwrap_or(0) < 2 {
        assert!(started.elapsed() < Duration::from_secs(60), "collection did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(900));
    child.kill().expect("SIGKILL");
    child.wait().expect("reaped");

    let mut files: Vec<PathBuf> =
        std::fs::read_dir(dir.path()).expect("dir").map(|e| e.expect("entry").path()).collect();
    files.sort();
    let cut = files.last().expect("a file").clone();
    assert!(
        cut.to_string_lossy().ends_with(".mcap.part"),
        "an unfinished episode keeps its .part name: {}",
        cut.display()
    );
    // Finished episodes are whole; the one being written is not readable as it is…
    for f in &files[..files.len() - 1] {
        Episode::open(f).unwrap_or_else(|e| panic!("{e}"));
    }
    let e = mcr_err(&["inspect", cut.to_str().expect("utf-8")]);
    assert!(e.contains("--recover"), "the error should point at --recover:\n{e}");
    // …until --recover rebuilds it from every complete chunk.
    let fixed = dir.path().join("recovered.mcap.fixed");
    let out = mcr_ok(&[
        "inspect",
        cut.to_str().expect("utf-8"),
        "--recover",
        fixed.to_str().expect("utf-8"),
    ]);
    assert!(out.contains("recovered"), "{out}");
    let episode = Episode::open(&fixed).expect("the recovered file opens");
    assert_eq!((episode.meta.task.as_str(), episode.meta.success), ("sweep", None));
    let summary = episode.summary();
    let joints = summary.topics.iter().find(|t| t.topic == "/joint_states").expect("joint states");
    println!(
        "recovered {:.2} s of the cut episode ({} joint states)",
        summary.duration_s, joints.count
    );
    assert!(joints.max_gap_s < 0.0021, "a gap of {} s inside the recovered data", joints.max_gap_s);
    // The independent reader agrees on what is there.
    let theirs = dump(&fixed, true);
    assert_eq!(theirs["topics"]["/joint_states"]["count"].as_u64(), Some(joints.count as u64));
    // What the cut took is bounded by the flush period (0.5 s of recording): the original file
    // holds at most that much more joint-state data than the recovered one.
    let size_cut = std::fs::metadata(&cut).expect("size").len();
    let size_fixed = std::fs::metadata(&fixed).expect("size").len();
    let per_second = 30.0 * 640.0 * 480.0 * 3.0;
    assert!(
        (size_cut as f64) < size_fixed as f64 + per_second * 0.6 + 2e6,
        "the cut file has {size_cut} bytes, the recovered {size_fixed}"
    );
}

#[test]
fn a_disk_that_fills_mid_episode_is_reported_at_once_and_what_was_written_is_kept() {
    let Some(disk) = on_small_disk(
        "record::a_disk_that_fills_mid_episode_is_reported_at_once_and_what_was_written_is_kept",
        "6m",
    ) else {
        return;
    };
    let path = disk.join("lift_000.mcap");
    let options =
        RecordOptions { image_format: mcr::record::ImageFormat::Raw, ..RecordOptions::default() };
    let recorder = Recorder::start(&path, &test_episode_meta(10.0), options).expect("start");
    // Raw 640x480 frames (0.9 MB) at 30 Hz: the 6 MB disk is full within a quarter of a second.
    let frame = mcr::msg::Image {
        header: mcr::msg::Header {
            stamp: mcr::msg::Time::from_nanos(1),
            frame_id: "camera".into(),
        },
        height: 480,
        width: 640,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 640 * 3,
        data: vec![77; 640 * 480 * 3],
    };
    let started = std::time::Instant::now();
    let mut sent = 0u32;
    let why = loop {
        if let Some(why) = recorder.failure() {
            break why;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "{sent} frames (~{} MB) on a 6 MB disk and no failure reported",
            sent * 9 / 10
        );
        recorder.record(i64::from(sent) * 33_000_000, Sample::Image(frame.clone()));
        recorder.record(i64::from(sent) * 33_000_000, Sample::Action([0.0; 7]));
        sent += 1;
        std::thread::sleep(Duration::from_millis(33));
    };
    println!(
        "the recorder reported after {sent} frames, {:.2} s: {why}",
        started.elapsed().as_secs_f64()
    );
    assert!(sent >= 3, "the failure came at the first write, not mid-episode ({sent} frames)");
    assert!(why.contains("No space left"), "{why}");
    // Finishing says so too, and leaves the .part file (no episode of that name pretends to exist).
    let e = recorder.finish(&test_episode_meta(10.0)).expect_err("a full disk cannot finish");
    assert!(e.to_string().contains("No space left") && e.to_string().contains("--recover"), "{e}");
    assert!(!path.exists());
    let part = mcr::record::part_path(&path);
    let out = tempfile::tempdir().expect("tempdir");
    let fixed = out.path().join("recovered.mcap");
    let said = mcr_ok(&[
        "inspect",
        part.to_str().expect("utf-8"),
        "--recover",
        fixed.to_str().expect("utf-8"),
    ]);
    let episode = Episode::open(&fixed).unwrap_or_else(|e| panic!("{e}\n{said}"));
    let frames = episode
        .summary()
        .topics
        .iter()
        .find(|t| t.topic.ends_with("image_raw"))
        .map_or(0, |t| t.count);
    println!("recovered {frames} frames");
    assert!(frames >= 2, "{said}");
}

#[test]
fn bad_files_give_named_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Not MCAP at all.
    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, "just some text\n").expect("write");
    assert!(mcr_err(&["inspect", text.to_str().expect("utf-8")]).contains("not an MCAP file"));
    // An episode with zero steps.
    let empty = dir.path().join("empty.mcap");
    Recorder::start(&empty, &test_episode_meta(10.0), RecordOptions::default())
        .expect("start")
        .finish(&test_episode_meta(10.0))
        .expect("finish");
    let e = Episode::open(&empty).expect("opens").steps().expect_err("no steps");
    assert!(e.to_string().contains("zero steps"), "{e}");
    assert!(mcr_err(&["replay", empty.to_str().expect("utf-8")]).contains("zero steps"));
    // Actions but no camera.
    let blind = dir.path().join("blind.mcap");
    let r =
        Recorder::start(&blind, &test_episode_meta(10.0), RecordOptions::default()).expect("start");
    r.record(1, Sample::Action([0.0; 7]));
    r.finish(&test_episode_meta(10.0)).expect("finish");
    let e = Episode::open(&blind).expect("opens").steps().expect_err("no images");
    assert!(
        e.to_string().contains("no camera images") && e.to_string().contains("blind.mcap"),
        "{e}"
    );
    // A folder that is not there is a clear error naming the file, not a panic.
    let nowhere = dir.path().join("missing/episode.mcap");
    let e = Recorder::start(&nowhere, &test_episode_meta(10.0), RecordOptions::default())
        .err()
        .expect("an error");
    assert!(e.to_string().contains("missing/episode.mcap.part"), "{e}");
}
