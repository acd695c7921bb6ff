//! Reading LeRobot datasets: a DROID-shaped dataset written by lerobot's own writer (v3.0, AV1)
//! and the same episodes laid out as v2.1 (H.264 and HEVC), read row for row and frame for frame
//! against PyAV;
//! `mcr pretrain` on them (alone, and mixed with mcr's episodes where the sizes agree);
//! `mcr export` → reader → the same demos `mcr train` learns from; damaged datasets refused
//! naming the episode, the file and the timestamp.

use std::path::{Path, PathBuf};

use mcr::lerobot::{Dataset, Layout};
use serde_json::Value;

use super::common::{mcr_err, mcr_ok, run_python};

const CAMERAS: [&str; 2] = ["observation.images.exterior_1_left", "observation.images.wrist_left"];

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8")
}

/// A DROID-shaped dataset of `episodes` episodes (12-14 frames each) by lerobot's writer.
fn droid(dir: &Path, name: &str, episodes: usize, v21: bool) -> (PathBuf, Value) {
    let root = dir.join(name);
    let mut args = vec!["droid".to_owned(), s(&root).to_owned(), episodes.to_string(), "12".into()];
    if v21 {
        args.push("--v21".into());
    }
    let out = run_python("lerobot_fixture.py", &args);
    let line = out.lines().rev().find(|l| l.starts_with('{')).expect("fixture prints JSON");
    (root, serde_json::from_str(line).expect("JSON"))
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().expect("array").iter().map(|x| x.as_f64().expect("number") as f32).collect()
}

/// Every frame of `episode` of `camera` from mcr's reader against PyAV's decoding with
/// lerobot's timestamp selection: (mean absolute difference, largest, frames).
fn compare_with_pyav(ds: &Dataset, position: usize, camera: &str, work: &Path) -> (f64, u8, usize) {
    let entry = &ds.episodes()[position];
    let out = work.join(format!("pyav-{}-{}", entry.index, camera));
    let printed = run_python(
        "lerobot_fixture.py",
        &["decode", s(ds.root()), camera, &entry.index.to_string(), s(&out)],
    );
    println!("PyAV (lerobot's selection), episode {}: {}", entry.index, printed.trim());
    let rows = ds.rows(position, &["observation.state"]).expect("rows");
    let positions: Vec<usize> = (0..entry.length).collect();
    let frames = ds.frames(position, camera, &rows, &positions).expect("frames decode");
    // Far-apart frames (pre-training's samples) are reached by seeking again: the same frames.
    let sparse = [entry.length - 1, 0, entry.length / 2];
    for (&p, frame) in
        sparse.iter().zip(ds.frames(position, camera, &rows, &sparse).expect("sparse"))
    {
        assert!(
            frame == frames[p],
            "frame {p} reached by seeking differs from the one decoded through"
        );
    }
    let (mut sum, mut max, mut n) = (0u64, 0u8, 0usize);
    for (p, frame) in frames.iter().enumerate() {
        assert_eq!((frame.width, frame.height), (320, 180), "frame {p} is the feature's size");
        let theirs = std::fs::read(out.join(format!("{p}.rgb"))).expect("PyAV's frame");
        assert_eq!(theirs.len(), frame.rgb.len(), "frame {p}: same size as PyAV's");
        for (a, b) in frame.rgb.iter().zip(&theirs) {
            let d = a.abs_diff(*b);
            sum += u64::from(d);
            max = max.max(d);
            n += 1;
        }
    }
    (sum as f64 / n as f64, max, frames.len())
}

#[test]
fn lerobots_writer_reads_as_pyav_decodes_it_in_both_layouts_and_three_codecs() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (name, v21) in [("droid-v30", false), ("droid-v21", true)] {
        let (root, made) = droid(dir.path(), name, 4, v21);
        let started = std::time::Instant::now();
        let ds = Dataset::open(&root).expect("opens");
        println!("{name}: opened in {:.1} ms", started.elapsed().as_secs_f64() * 1e3);
        assert_eq!(ds.version(), made["version"].as_str().expect("version"));
        assert_eq!(ds.layout(), if v21 { Layout::PerEpisode } else { Layout::Shared });
        assert!((ds.fps() - 15.0).abs() < 1e-12, "DROID's 15 fps");
        let lengths: Vec<usize> = ds.episodes().iter().map(|e| e.length).collect();
        assert_eq!(lengths, [12, 13, 14, 12], "lengths from the episodes' metadata");
        assert_eq!(ds.episodes()[1].tasks, ["wipe the table"]);
        let state = ds.feature("observation.state", false).expect("state");
        assert_eq!(state.dim(), 8);
        assert_eq!(state.names.as_ref().expect("names")[7], "gripper", "DROID's {{axes: …}} names");

        // Rows: the first episode's first row exactly as the writer was given it, timestamps on
        // the 1/fps grid.
        let rows = ds
            .rows(0, &["observation.state", "action", "observation.state.cartesian_position"])
            .expect("rows");
        for (i, key) in ["observation.state", "action", "observation.state.cartesian_position"]
            .iter()
            .enumerate()
        {
            let want = floats(&made["first_rows"][key]);
            assert_eq!(&rows.columns[i][..want.len()], want.as_slice(), "{name}: {key}, row 0");
        }
        for (f, t) in rows.timestamps.iter().enumerate() {
            assert!((t - f as f64 / 15.0).abs() < 1e-6, "{name}: frame {f} at {t} s");
        }
        // Statistics: lerobot's stats.json (v3.0) or the per-episode ones pooled (v2.1).
        let m = ds.stats("action").expect("stats");
        if let Some(stats) = made["stats"].as_object() {
            let want = floats(&stats["action"]["mean"]);
            for (a, b) in m.mean.iter().zip(&want) {
                assert!(
                    (a - f64::from(*b)).abs() < 1e-6,
                    "{name}: action mean {a} vs lerobot's {b}"
                );
            }
        }
        // Frames: both cameras of two episodes, the second one starting part-way into v3.0's
        // shared video file.
        for position in [0, 2] {
            for camera in CAMERAS {
                let (mean, max, n) = compare_with_pyav(&ds, position, camera, dir.path());
                println!(
                    "{name}, episode {position}, {camera}: {n} frames, mean |mcr - PyAV| {mean:.3} / 255, largest {max}"
                );
                assert!(mean <= 1.0, "{name}: mean difference {mean} / 255 over 1 / 255");
            }
        }
    }
}

#[test]
fn pretraining_reads_a_lerobot_dataset_and_mixes_sources_only_where_sizes_agree() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (root, made) = droid(dir.path(), "droid", 6, false);
    // MCR's DROID state is several features side by side: sized and read that way.
    let select = mcr::pretrain::LerobotSelect {
        camera: Some(CAMERAS[1].into()),
        state: vec![
            "observation.state.cartesian_position".into(),
            "observation.state.joint_position".into(),
        ],
        action: vec!["action.cartesian_velocity".into()],
    };
    let data = mcr::pretrain::load(
        std::slice::from_ref(&root),
        &select,
        1,
        &indicatif::ProgressBar::hidden(),
    )
    .expect("loads");
    assert_eq!(data.dims, mcr::pretrain::DataDims { state: 13, action: 6 });
    assert!((data.control_rate_hz - 15.0).abs() < 1e-12);
    let mut pre = mcr::policy::Preprocessor::default();
    let read = data.episodes[0].read(&[0, 3], &mut pre).expect("a sample reads");
    assert_eq!(read.frames.len(), 2);
    assert_eq!(
        (read.frames[0].width, read.frames[0].height),
        (455, 256),
        "the runtime's 256 short side"
    );
    let mut want = floats(&made["first_rows"]["observation.state.cartesian_position"]);
    want.extend(&floats(&made["first_rows"]["observation.state"])[..7]);
    assert_eq!(&read.states[..13], want.as_slice(), "row 0: cartesian position, then joints");
    let pretrain = |out: &Path, loaders: &str| {
        let printed = mcr_ok(&[
            "pretrain",
            "--data",
            s(&root),
            "--camera",
            CAMERAS[1],
            "--state",
            "observation.state.cartesian_position,observation.state.joint_position",
            "--action",
            "action.cartesian_velocity",
            "--out",
            s(out),
            "--steps",
            "3",
            "--batch",
            "4",
            "--checkpoint-every",
            "3",
            "--threads",
            "1",
            "--loaders",
            loaders,
        ]);
        println!("{printed}");
        assert!(out.is_file(), "the encoder file is written");
        let curves: Value = serde_json::from_str(
            &std::fs::read_to_string(out.with_extension("pretrain").join("curves.json"))
                .expect("curves"),
        )
        .expect("JSON");
        curves
    };
    let out = dir.path().join("droid-r18.safetensors");
    let curves = pretrain(&out, "1");
    // Three loader threads build the same batches: the same losses, step for step.
    let three = pretrain(&dir.path().join("three-loaders.safetensors"), "3");
    for term in ["tcl", "dynamics", "action"] {
        assert_eq!(curves[term], three[term], "{term} with 1 and 3 loaders");
    }
    assert_eq!(curves["steps_done"], 3);
    for term in ["tcl", "dynamics", "action"] {
        assert!(
            curves[term]
                .as_array()
                .expect(term)
                .iter()
                .all(|v| v.as_f64().is_some_and(f64::is_finite)),
            "{term}: finite losses"
        );
    }
    // --resume refuses other features: they are other data.
    let err = mcr_err(&[
        "pretrain",
        "--data",
        s(&root),
        "--out",
        s(&out),
        "--steps",
        "4",
        "--batch",
        "4",
        "--checkpoint-every",
        "3",
        "--threads",
        "1",
        "--resume",
    ]);
    assert!(err.contains("the data changed"), "{err}");

    // mcr's own episodes (16-d states, 7-d actions at 10 Hz) beside DROID's (8-d, 8-d, 15 fps).
    let (demos, _) = super::train::fixtures();
    let err = mcr_err(&[
        "pretrain",
        "--data",
        s(demos),
        s(&root),
        "--out",
        s(&dir.path().join("mixed.safetensors")),
        "--steps",
        "1",
    ]);
    assert!(err.contains("recorded at 15 Hz, but") && err.contains("one control rate"), "{err}");

    // An export of mcr's episodes mixes with the episodes themselves: same rate, same sizes.
    let export = dir.path().join("export");
    mcr_ok(&["export", s(demos), s(&export)]);
    let data = mcr::pretrain::load(
        &[demos.clone(), export.clone()],
        &Default::default(),
        2,
        &indicatif::ProgressBar::hidden(),
    )
    .expect("mixed sources load");
    let alone = mcr::pretrain::load(
        std::slice::from_ref(demos),
        &Default::default(),
        2,
        &indicatif::ProgressBar::hidden(),
    )
    .expect("loads");
    assert_eq!(data.episodes.len(), 2 * alone.episodes.len());
    assert_eq!(data.dims, mcr::pretrain::DataDims::CELL);
    // The export's stats.json and mcr's own statistics of the same steps pool to the same values.
    for (a, b) in data.action_mean.iter().zip(&alone.action_mean) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1e-3), "action mean {a} vs {b}");
    }
    for (a, b) in data.state_std.iter().zip(&alone.state_std) {
        assert!((a - b).abs() <= 1e-4 * b.abs().max(1e-2), "state std {a} vs {b}");
    }
}

#[test]
fn an_export_reads_back_as_the_same_demos_and_trains_the_same_head() {
    let (demos, encoder) = super::train::fixtures();
    let dir = tempfile::tempdir().expect("tempdir");
    let sub = dir.path().join("demos");
    std::fs::create_dir_all(&sub).expect("dir");
    let mut files: Vec<PathBuf> = std::fs::read_dir(demos)
        .expect("demos")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    for f in &files[..5] {
        std::fs::copy(f, sub.join(f.file_name().expect("name"))).expect("copy");
    }
    let export = dir.path().join("export");
    mcr_ok(&["export", s(&sub), s(&export)]);

    // Rows: state and action exactly as mcr's reader pairs them; frames the recorded JPEGs.
    let ds = Dataset::open(&export).expect("opens");
    assert_eq!(ds.episodes().len(), 5);
    let camera = "observation.images.front";
    for (position, file) in files[..5].iter().enumerate() {
        let episode = mcr::record::Episode::open(file).expect("episode");
        let steps = episode.steps().expect("steps");
        let rows = ds.rows(position, &["observation.state", "action"]).expect("rows");
        let state: Vec<f32> = steps.iter().flat_map(|s| s.proprio.to_vector()).collect();
        let action: Vec<f32> = steps.iter().flat_map(|s| s.action.to_vector()).collect();
        assert_eq!(rows.columns[0], state, "episode {position}: state exactly");
        assert_eq!(rows.columns[1], action, "episode {position}: action exactly");
        let picks = [0, steps.len() / 2, steps.len() - 1];
        let frames = ds.frames(position, camera, &rows, &picks).expect("frames");
        for (&p, frame) in picks.iter().zip(&frames) {
            let recorded = mcr::policy::preprocess::to_packed_rgb(&steps[p].image).expect("rgb");
            assert_eq!(
                frame.rgb,
                recorded.as_ref(),
                "episode {position}, step {p}: the same pixels"
            );
        }
    }

    // Training on the export is training on the episodes: same features, same split, same head.
    let train = |demos: &Path, out: &Path| {
        mcr_ok(&[
            "train",
            "--demos",
            s(demos),
            "--encoder",
            s(encoder),
            "--out",
            s(out),
            "--epochs",
            "5",
            "--threads",
            "1",
        ]);
        let report: Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("train_report.json")).expect("report"),
        )
        .expect("JSON");
        report
    };
    let (a, b) = (train(&sub, &dir.path().join("a")), train(&export, &dir.path().join("b")));
    println!("val NLL from the episodes {}, from the export {}", a["val_nll"], b["val_nll"]);
    for key in
        ["train_samples", "val_samples", "train_nll", "val_nll", "best_epoch", "val_action_r2"]
    {
        assert_eq!(a[key], b[key], "{key}");
    }
}

#[test]
fn an_episode_marked_failed_is_left_out_of_the_demos_in_either_form() {
    let dir = tempfile::tempdir().expect("tempdir");
    let episodes = dir.path().join("episodes");
    std::fs::create_dir_all(&episodes).expect("dir");
    for (i, verdict) in [true, false, true].into_iter().enumerate() {
        super::export::jittery_episode(&episodes.join(format!("e{i}.mcap")), Some(verdict));
    }
    let export = dir.path().join("export");
    mcr_ok(&["export", s(&episodes), s(&export)]);
    let squares = || mcr::train::Observe::Squares(mcr::train::Trainee::scratch_squares());
    let load = |d: &Path| {
        mcr::train::load_demos(d, squares(), &indicatif::ProgressBar::hidden()).expect("loads")
    };
    let (mcap, lerobot) = (load(&episodes), load(&export));
    assert_eq!((mcap.episodes.len(), mcap.skipped_failures), (2, 1));
    assert_eq!((lerobot.episodes.len(), lerobot.skipped_failures), (2, 1), "next.success read");
    for (a, b) in mcap.episodes.iter().zip(&lerobot.episodes) {
        assert!(a.observations.equal(&b.observations) && a.actions.equal(&b.actions));
    }
    // The same sizes under other names are another robot's spaces: refused, naming them.
    let info = export.join("meta").join("info.json");
    let text = std::fs::read_to_string(&info).expect("info");
    std::fs::write(&info, text.replace("\"ee_x\"", "\"tcp_x\"")).expect("write");
    let err = match mcr::train::load_demos(&export, squares(), &indicatif::ProgressBar::hidden()) {
        Ok(_) => panic!("renamed state dimensions accepted"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("tcp_x where the cell has ee_x"), "{err}");
}

#[test]
fn damaged_or_foreign_datasets_are_refused_naming_what_is_wrong() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (root, _) = droid(dir.path(), "droid", 4, false);
    let ds = Dataset::open(&root).expect("opens");
    // What a user looks at first: mcr inspect on the dataset.
    let shown = mcr_ok(&["inspect", s(&root)]);
    println!("{shown}");
    assert!(shown.contains("LeRobot dataset v3.0, 4 episodes, 51 frames at 15 fps"), "{shown}");
    assert!(
        shown.contains("observation.images.wrist_left") && shown.contains("[180, 320, 3]"),
        "{shown}"
    );
    assert!(
        shown.contains("[joint_0, joint_1, joint_2, joint_3, joint_4, joint_5, joint_6, gripper]"),
        "{shown}"
    );

    // A DROID dataset is not the cell's spaces: train refuses it, saying what differs.
    let err = mcr_err(&[
        "train",
        "--demos",
        s(&root),
        "--random-encoder",
        "conv4",
        "--out",
        s(&dir.path().join("bundle")),
    ]);
    assert!(err.contains("observation.state has 8 values, the cell's has 16"), "{err}");

    // A feature that is not there names the ones that are.
    let err = ds.feature("observation.images.top", true).expect_err("no such camera").to_string();
    assert!(err.contains("observation.images.exterior_1_left"), "{err}");

    // A video cut short: the frames past its end are missing, named by episode and timestamp.
    let video = root.join("videos").join(CAMERAS[0]).join("chunk-000").join("file-000.mp4");
    let bytes = std::fs::read(&video).expect("video");
    std::fs::write(&video, &bytes[..bytes.len() / 2]).expect("truncate");
    let last = ds.episodes().len() - 1;
    let rows = ds.rows(last, &["action"]).expect("rows");
    let n = ds.episodes()[last].length;
    let err = ds.frames(last, CAMERAS[0], &rows, &[n - 1]).expect_err("cut short").to_string();
    println!("{err}");
    assert!(
        err.contains("episode 3") && err.contains(CAMERAS[0]) && err.contains("file-000.mp4"),
        "{err}"
    );
    // Pre-training on it stops at the first step that needs a lost frame, while its other loader
    // threads are still building steps that decode: none of them holds the run open.
    let err = mcr_err(&[
        "pretrain",
        "--data",
        s(&root),
        "--camera",
        CAMERAS[0],
        "--out",
        s(&dir.path().join("enc.safetensors")),
        "--steps",
        "50",
        "--batch",
        "2",
        "--threads",
        "1",
        "--loaders",
        "3",
    ]);
    assert!(err.contains("no frame within") && err.contains(CAMERAS[0]), "{err}");
    std::fs::remove_file(&video).expect("remove");
    let err = ds.frames(0, CAMERAS[0], &rows, &[0]).expect_err("missing file").to_string();
    assert!(err.contains("episode 0") && err.contains("cannot open the video"), "{err}");

    // A data file whose rows disagree with the metadata.
    let info = root.join("meta").join("info.json");
    let text = std::fs::read_to_string(&info).expect("info");
    std::fs::write(&info, text.replace("\"v3.0\"", "\"v1.6\"")).expect("write");
    let err = Dataset::open(&root).expect_err("old version").to_string();
    assert!(err.contains("v1.6") && err.contains("v3.0 and v2.1"), "{err}");
    std::fs::write(&info, "{\"codebase_version\": \"v3.0\"").expect("write");
    let err = Dataset::open(&root).expect_err("cut JSON").to_string();
    assert!(err.contains("info.json"), "{err}");
}
