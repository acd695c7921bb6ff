//! The rerun views, read back by rerun's own Python SDK (`tests/python/rrd_dump.py`): an episode
//! that `mcr view` draws into an .rrd holds the layout's entities, a frame, a crop and the arm
//! at every step, the recorded actions and JPEGs (byte for byte) as the Python MCAP reader decodes
//! them from the episode, and its start and verdict as events; in-process demos and rollouts drawn live, one recording
//! per episode, with every step, the task object, Grad-CAM over the crop and the verdict.

use std::path::Path;

use super::common::{mcr_err, mcr_ok, random_policy, repo, run_python};

/// An .rrd as rerun's Python SDK reads it (`rrd_dump.py`).
fn read_rrd(rrd: &Path) -> serde_json::Value {
    serde_json::from_str(&run_python("rrd_dump.py", &[rrd])).expect("rrd_dump.py prints JSON")
}

fn rows(dump: &serde_json::Value, path: &str) -> usize {
    dump[path]["rows"].as_u64().unwrap_or(0) as usize
}

fn texts(dump: &serde_json::Value) -> Vec<String> {
    dump["/events"]["texts"]
        .as_array()
        .map_or_else(Vec::new, |t| t.iter().filter_map(|v| v.as_str().map(str::to_owned)).collect())
}

#[test]
fn mcr_view_draws_an_episode_that_rerun_reads_back_with_its_recorded_actions() {
    let dir = tempfile::tempdir().expect("tempdir");
    let demos = dir.path().join("demos");
    mcr_ok(&[
        "collect",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--keep-failures",
        "--out",
        demos.to_str().expect("utf-8"),
    ]);
    let file = mcr::record::episode_files(&demos)
        .expect("list")
        .into_iter()
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .expect("an episode");
    let rrd = dir.path().join("lift.rrd");
    let config = repo().join("launch_configs/robot.toml");
    let save = format!("save={}", rrd.display());
    let said = mcr_ok(&[
        "view",
        file.to_str().expect("utf-8"),
        "--rerun",
        &save,
        "--config",
        config.to_str().expect("utf-8"),
    ]);
    let steps: usize = said
        .rsplit(": ")
        .next()
        .and_then(|s| s.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{said}"));
    assert!(steps > 20, "{said}");

    let dump: serde_json::Value =
        serde_json::from_str(&run_python("rrd_dump.py", &[&rrd])).expect("rrd_dump.py prints JSON");
    let entity = |path: &str| {
        dump.get(path).unwrap_or_else(|| {
            panic!(
                "no {path} in the recording: {:?}",
                dump.as_object().map(|o| o.keys().collect::<Vec<_>>())
            )
        })
    };
    let rows = |path: &str| entity(path)["rows"].as_u64().unwrap_or(0) as usize;
    let has = |path: &str, component: &str| {
        entity(path)["components"].as_array().is_some_and(|c| c.iter().any(|v| v == component))
    };
    // The scene, drawn once: the workspace, the camera's pose and pinhole.
    assert!(
        has("/world/workspace", "Boxes3D:half_sizes")
            && has("/world/camera", "Transform3D:translation"),
        "{dump}"
    );
    assert!(
        has("/world/camera/image", "Pinhole:image_from_camera"),
        "no pinhole: {}",
        entity("/world/camera/image")
    );
    // One JPEG frame (in the pinhole), one 224² crop, one arm pose and one action per step.
    assert!(
        has("/world/camera/image", "EncodedImage:blob") && has("/encoder/crop", "Image:buffer"),
        "{dump}"
    );
    assert_eq!(rows("/encoder/crop"), steps);
    assert_eq!(rows("/world/arm"), steps);
    assert_eq!(rows("/action"), steps);
    let step_times: Vec<u64> = entity("/action")["steps"]
        .as_array()
        .expect("steps")
        .iter()
        .filter_map(serde_json::Value::as_u64)
        .collect();
    assert_eq!(step_times, (0..steps as u64).collect::<Vec<_>>(), "the step timeline");

    // The actions are the episode's own, as the Python MCAP reader decodes them: the last
    // `steps` of them (mcr view, like training, starts at the first action with a frame).
    let args = [file.as_os_str(), std::ffi::OsStr::new("--jpeg-sha256")];
    let mcap: serde_json::Value =
        serde_json::from_str(&run_python("mcap_dump.py", &args)).expect("mcap_dump.py prints JSON");
    let recorded: Vec<Vec<f64>> = mcap["topics"]["/mcr/action"]["samples"]
        .as_array()
        .expect("actions in the episode")
        .iter()
        .map(|s| {
            s["data"]
                .as_array()
                .expect("data")
                .iter()
                .filter_map(serde_json::Value::as_f64)
                .collect()
        })
        .collect();
    assert!(recorded.len() >= steps);
    let tail = &recorded[recorded.len() - steps..];
    let drawn: Vec<Vec<f64>> = entity("/action")["scalars"]
        .as_array()
        .expect("scalars")
        .iter()
        .map(|row| {
            row.as_array().expect("a row").iter().filter_map(serde_json::Value::as_f64).collect()
        })
        .collect();
    assert_eq!(drawn, tail, "the drawn actions differ from the episode's");

    // The frames are the episode's JPEGs as recorded, byte for byte, not encoded again.
    let recorded: std::collections::HashSet<&str> = mcap["topics"]
        ["/camera/camera/color/image_raw/compressed"]["sha256"]
        .as_array()
        .expect("the camera's JPEGs")
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    let shown: Vec<&str> = entity("/world/camera/image")["blob_sha256"]
        .as_array()
        .expect("blob hashes")
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    assert_eq!(shown.len(), steps, "one JPEG per step");
    assert!(
        shown.iter().all(|h| recorded.contains(h)),
        "a drawn frame is not one of the episode's JPEGs (re-encoded?)"
    );

    // The start and the verdict as events.
    let episode = mcr::record::Episode::open(&file).expect("episode");
    let texts: Vec<&str> = entity("/events")["texts"]
        .as_array()
        .expect("texts")
        .iter()
        .filter_map(serde_json::Value::as_str)
        .collect();
    let verdict = if episode.meta.success == Some(true) {
        "episode end: succeeded"
    } else {
        "episode end: failed"
    };
    assert!(
        texts.first().is_some_and(|t| t.starts_with("episode start: lift"))
            && texts.last() == Some(&verdict),
        "{texts:?}"
    );

    // A view target that is not one says what is.
    let err = mcr_err(&["view", file.to_str().expect("utf-8"), "--rerun", "save=out.txt"]);
    assert!(err.contains("must end in .rrd"), "{err}");
}

#[test]
fn collect_and_eval_draw_every_step_of_each_episode_with_the_object_grad_cam_and_the_verdict() {
    let dir = tempfile::tempdir().expect("tempdir");
    let demos = dir.path().join("demos");
    let save = format!("save={}", dir.path().join("collect.rrd").display());
    mcr_ok(&[
        "collect",
        "--task",
        "lift",
        "--episodes",
        "2",
        "--keep-failures",
        "--out",
        demos.to_str().expect("utf-8"),
        "--rerun",
        &save,
    ]);
    // Several episodes: one recording each, named after the episode, as `mcr view` names them.
    for seed in [1000, 1001] {
        let episode = mcr::record::Episode::open(&demos.join(format!("lift_{seed:05}.mcap")))
            .expect("episode");
        let dump = read_rrd(&dir.path().join(format!("collect-lift_{seed:05}.rrd")));
        // The in-process loop waits for its view: one step drawn per action recorded.
        let actions = episode.actions().expect("actions").len();
        assert_eq!(rows(&dump, "/action"), actions, "seed {seed}");
        assert_eq!(rows(&dump, "/world/object"), actions, "the task object at every step");
        assert!(
            rows(&dump, "/world/camera/image") > actions / 2,
            "frames drawn: {}",
            rows(&dump, "/world/camera/image")
        );
        let verdict = if episode.meta.success == Some(true) {
            "episode end: succeeded"
        } else {
            "episode end: failed"
        };
        assert_eq!(texts(&dump).last().map(String::as_str), Some(verdict), "seed {seed}");
    }

    // A rollout of a (random) policy with Grad-CAM: every new frame's crop has its heat map.
    let bundle = random_policy(dir.path());
    let out = dir.path().join("eval");
    let save = format!("save={}", dir.path().join("eval.rrd").display());
    let b = bundle.to_str().expect("utf-8");
    mcr_ok(&[
        "eval",
        "--task",
        "lift",
        "--policy",
        b,
        "--trials",
        "1",
        "--out",
        out.to_str().expect("utf-8"),
        "--rerun",
        &save,
        "--gradcam",
        // A random head never lifts, so its trial would run the whole limit (150 steps);
        // 25 draw every kind of row as well.
        "--max-steps",
        "25",
    ]);
    let trial: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(out.join("trials.jsonl"))
            .expect("trials.jsonl")
            .lines()
            .next()
            .expect("a trial"),
    )
    .expect("json");
    let dump = read_rrd(&dir.path().join("eval.rrd"));
    let steps = trial["steps"].as_u64().expect("steps") as usize;
    assert_eq!(steps, 25, "--max-steps ends the trial: {trial}");
    assert_eq!(rows(&dump, "/action"), steps, "{trial}");
    let crops = rows(&dump, "/encoder/crop");
    assert!(
        crops > 0 && rows(&dump, "/encoder/crop/gradcam") == crops,
        "{crops} crops, {} heat maps",
        rows(&dump, "/encoder/crop/gradcam")
    );
    assert!(
        dump["/encoder/crop/gradcam"]["components"]
            .as_array()
            .is_some_and(|c| c.iter().any(|v| v == "Image:buffer")),
        "{}",
        dump["/encoder/crop/gradcam"]
    );
    let verdict =
        if trial["success"] == true { "episode end: succeeded" } else { "episode end: failed" };
    assert_eq!(texts(&dump).last().map(String::as_str), Some(verdict));

    // --gradcam needs a view to draw in.
    let err = mcr_err(&["eval", "--task", "lift", "--policy", b, "--trials", "1", "--gradcam"]);
    assert!(err.contains("--rerun"), "{err}");
}
