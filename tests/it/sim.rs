//! The MuJoCo stand-in: real physics and real rendering (EGL on the CPU).

use mcr::config::{read_toml, CameraCalibration, Home};
use mcr::robot::kinematics;
use mcr::sim::{Cell, Failure, Start, TaskKind};
use mcr::spaces::{Action, ImageFrame};
use nalgebra::Vector3;

use super::common::{mcr_ok, repo};

const PERIOD_S: f64 = 0.1;

fn cell(kind: TaskKind) -> Cell {
    let camera: CameraCalibration =
        read_toml(&repo().join("calib/d435i.toml")).expect("camera calibration");
    let home: Home = read_toml(&repo().join("calib/home.toml")).expect("home");
    Cell::new(kind, &camera, &home).expect("the scene builds")
}

/// Run the scripted expert until success or `max_steps`; returns the step it succeeded at.
fn run_expert(c: &mut Cell, seed: u64, max_steps: usize) -> Option<usize> {
    c.reset(Start::seed(seed));
    (0..max_steps).find(|_| {
        let a = c.expert_action(PERIOD_S);
        c.step(&a, PERIOD_S);
        c.success()
    })
}

#[test]
fn mujoco_arm_matches_the_dh_kinematics() {
    let mut c = cell(TaskKind::Lift);
    let mut state = 12345u64;
    for _ in 0..50 {
        let q: [f64; 6] = std::array::from_fn(|_| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * std::f64::consts::PI
        });
        c.set_joint_positions(&q);
        let sim = c.tool0_pose();
        let dh = kinematics::forward(&q);
        assert!(
            (sim.translation.vector - dh.translation.vector).norm() < 1e-9,
            "position at {q:?}"
        );
        assert!(sim.rotation.angle_to(&dh.rotation) < 1e-9, "orientation at {q:?}");
    }
}

/// Runs a task's expert on 20 seeds; it must succeed on at least 18 within `max_steps`.
fn expert_success_rate(kind: TaskKind, max_steps: usize) {
    let mut c = cell(kind);
    let results: Vec<Option<usize>> =
        (0..20).map(|seed| run_expert(&mut c, seed, max_steps)).collect();
    let ok = results.iter().filter(|r| r.is_some()).count();
    println!("{kind} expert: {ok}/20 seeds, steps to success {results:?}");
    assert!(ok >= 18, "{kind} expert succeeded on {ok}/20 seeds");
}

#[test]
fn lift_expert_succeeds_on_at_least_90_percent_of_seeds() {
    expert_success_rate(TaskKind::Lift, 200);
}

#[test]
fn sweep_expert_succeeds_on_at_least_90_percent_of_seeds() {
    expert_success_rate(TaskKind::Sweep, 300);
}

#[test]
fn rearrange_expert_succeeds_on_at_least_90_percent_of_seeds() {
    expert_success_rate(TaskKind::Rearrange, 300);
}

#[test]
fn end_effector_tracks_commanded_displacements() {
    // 2 cm per 0.1 s steps (0.2 m/s) in each axis direction, from the home pose.
    let mut c = cell(TaskKind::Lift);
    let mut worst: f64 = 0.0;
    for axis in 0..3 {
        for sign in [1.0, -1.0] {
            c.reset(Start::seed(0));
            let mut delta = Vector3::zeros();
            delta[axis] = 0.02 * sign;
            let action = Action {
                delta_position_m: delta,
                delta_rotation_rad: Vector3::zeros(),
                gripper: 0.0,
            };
            let start = c.tool0_pose().translation.vector;
            for _ in 0..5 {
                c.step(&action, PERIOD_S);
            }
            // Let the actuators settle for three periods with no motion.
            for _ in 0..3 {
                c.step(&Action::hold(0.0), PERIOD_S);
            }
            let moved = c.tool0_pose().translation.vector - start;
            worst = worst.max((moved - delta * 5.0).norm());
        }
    }
    println!("worst tracking error after 10 cm of commanded motion: {:.2} mm", worst * 1e3);
    assert!(
        worst < 0.001,
        "end effector missed its commanded displacement by {:.1} mm",
        worst * 1e3
    );
}

/// Mean absolute difference between two frames inside a pixel box.
fn region_diff(a: &ImageFrame, b: &ImageFrame, x0: usize, y0: usize, x1: usize, y1: usize) -> f64 {
    let w = a.width as usize;
    let mut sum = 0.0;
    for y in y0..y1 {
        for x in x0..x1 {
            for ch in 0..3 {
                let i = (y * w + x) * 3 + ch;
                sum += (f64::from(a.data[i]) - f64::from(b.data[i])).abs();
            }
        }
    }
    sum / ((x1 - x0) * (y1 - y0) * 3) as f64
}

#[test]
fn rendered_frames_show_each_task_object_and_its_motion() {
    for kind in TaskKind::ALL {
        let mut c = cell(kind);
        c.reset(Start::seed(0));
        let before = c.render().expect("renders");
        assert_eq!((before.width, before.height, before.data.len()), (640, 480, 640 * 480 * 3));
        // The object is where the camera model projects it: that pixel is not table-coloured.
        let (u, v) = c.project(&c.task_object_position()).expect("object in view");
        let (u, v) = (u as usize, v as usize);
        let pixel = |f: &ImageFrame, x: usize, y: usize| -> [u8; 3] {
            let i = (y * 640 + x) * 3;
            [f.data[i], f.data[i + 1], f.data[i + 2]]
        };
        let table = pixel(&before, 40, 450);
        let object = pixel(&before, u, v);
        let dist: i32 =
            table.iter().zip(object).map(|(a, b)| (i32::from(*a) - i32::from(b)).abs()).sum();
        assert!(
            dist > 60,
            "{kind}: object pixel {object:?} at ({u}, {v}) looks like the table {table:?}"
        );
        // Do the task: the object's old region changes, a far corner does not.
        run_expert(&mut c, 0, 300).unwrap_or_else(|| panic!("{kind} expert succeeds on seed 0"));
        let after = c.render().expect("renders");
        let near = region_diff(
            &before,
            &after,
            u.saturating_sub(8),
            v.saturating_sub(8),
            (u + 8).min(639),
            (v + 8).min(479),
        );
        let far = region_diff(&before, &after, 560, 400, 630, 470);
        println!("{kind}: mean change around the object {near:.1}, in a far corner {far:.1}");
        assert!(near > 20.0 && far < 2.0, "{kind}: near {near}, far {far}");
    }
}

#[test]
fn start_spread_shrinks_every_placement_towards_the_centre_and_replays() {
    // The bag's offset from the centre of its range scales with the spread, seed by seed.
    let mut c = cell(TaskKind::Lift);
    let centre = Vector3::new(0.48, 0.15, 0.0);
    let mut offsets = Vec::new();
    for seed in 0..8 {
        let at = |c: &mut Cell, spread| {
            c.reset(Start::with_spread(seed, spread).expect("valid spread"));
            (c.task_object_position() - centre).xy()
        };
        let (full, quarter) = (at(&mut c, 1.0), at(&mut c, 0.25));
        assert!(
            (quarter - full * 0.25).norm() < 1e-3,
            "seed {seed}: full {full:?}, quarter {quarter:?}"
        );
        offsets.push(full.norm());
    }
    assert!(
        offsets.iter().any(|&d| d > 0.05),
        "the full ranges should move the bag by centimetres: {offsets:?}"
    );
    for bad in [0.0, -0.5, 1.5, f64::NAN] {
        assert!(Start::with_spread(0, bad)
            .expect_err("out of range")
            .to_string()
            .contains("spread"));
    }
    // A demo at a narrow spread records it, and replays from it exactly.
    let dir = tempfile::tempdir().expect("tempdir");
    mcr_ok(&[
        "collect",
        "--task",
        "lift",
        "--episodes",
        "1",
        "--spread",
        "0.25",
        "--out",
        dir.path().to_str().expect("utf-8"),
    ]);
    let file = dir.path().join("lift_01000.mcap");
    assert!(
        (mcr::record::Episode::open(&file).expect("opens").meta.start_spread - 0.25).abs() < 1e-12,
        "the metadata should record spread 0.25"
    );
    let out = mcr_ok(&["replay", file.to_str().expect("utf-8")]);
    assert!(
        out.contains("matches the recording")
            && out.contains("final object position error: 0.00 mm"),
        "{out}"
    );
}

#[test]
fn the_safety_filter_keeps_the_fingertips_above_the_table() {
    // The repo's calibration: the tool length covers the stand-in's fingers.
    let setup =
        mcr::config::SimSetup::load(&repo().join("launch_configs/sim.toml")).expect("sim config");
    let tool = setup.workspace.tool_length_m;
    assert!(
        tool >= mcr::sim::scene::TCP_OFFSET_M,
        "calib/workspace.toml's tool is shorter than the stand-in's"
    );
    // Drive straight down, hard, for 4 s from home. The lowest the fingertips were commanded to
    // and got to (the table top is z = 0; the pads touch it with the tips at about 5 mm).
    let tip = nalgebra::Point3::new(0.0, 0.0, tool);
    let lowest_tip = |workspace: mcr::robot::safety::Workspace| {
        let filter = mcr::robot::safety::SafetyFilter::new(
            setup.limits.clone(),
            workspace,
            mcr::robot::safety::Horizon::ONE_PERIOD,
        );
        let mut c = cell(TaskKind::Lift);
        c.reset(Start::seed(0));
        let down = Action {
            delta_position_m: Vector3::new(0.0, 0.0, -0.025),
            delta_rotation_rad: Vector3::zeros(),
            gripper: 0.0,
        };
        let (mut commanded, mut reached) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..40 {
            let cmd = filter.filter(&down, &c.joint_positions(), PERIOD_S).expect("finite");
            commanded = commanded.min((cmd.target_in_base * tip).z);
            c.step(
                &Action {
                    delta_position_m: cmd.linear_m_s * PERIOD_S,
                    delta_rotation_rad: cmd.angular_rad_s * PERIOD_S,
                    gripper: 0.0,
                },
                PERIOD_S,
            );
            reached = reached.min((c.tool0_pose() * tip).z);
        }
        (commanded, reached)
    };
    let floor = setup.workspace.min_m[2];
    let (commanded, reached) = lowest_tip(setup.workspace.clone());
    let (flange_commanded, flange_reached) =
        lowest_tip(mcr::robot::safety::Workspace { tool_length_m: 0.0, ..setup.workspace.clone() });
    println!(
        "lowest fingertip, commanded / reached: tool bounded {:.1} / {:.1} mm (floor {:.1} mm); only the flange bounded {:.1} / {:.1} mm",
        commanded * 1e3,
        reached * 1e3,
        floor * 1e3,
        flange_commanded * 1e3,
        flange_reached * 1e3
    );
    assert!(
        commanded >= floor - 1e-6,
        "the filter commanded the fingertips to {commanded} m, below the floor {floor} m"
    );
    // The arm lags its command by up to a centimetre at speed, so the tips dip below the floor by
    // that much, but never reach the table.
    assert!(reached > 0.0075, "the fingertips came down to {reached} m");
    assert!(flange_commanded < 0.0, "bounding only the flange should have sent the fingers into the table: {flange_commanded} m");
}

/// The encoder sees the middle 420 x 420 pixels of the 640 x 480 frame (resize to 256 on the
/// short side, centre-crop 224): every start a task can draw must put its object in there, or no
/// policy can find it. (Before the camera was re-aimed, lift plates far to +y sat at the crop's
/// edge, and those were the trials pre-trained encoders failed.)
#[test]
fn every_start_puts_the_task_object_inside_the_encoders_crop() {
    let (left, right) = (58.0 * 640.0 / 341.0, 282.0 * 640.0 / 341.0);
    let (top, bottom) = (16.0 * 480.0 / 256.0, 240.0 * 480.0 / 256.0);
    const MARGIN_PX: f64 = 30.0;
    for kind in TaskKind::ALL {
        let mut c = cell(kind);
        let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
        for seed in 0..300 {
            c.reset(Start::seed(seed));
            let (u, v) = c
                .project(&c.task_object_position())
                .unwrap_or_else(|| panic!("{kind} seed {seed}: object out of the frame"));
            assert!(
                u > left + MARGIN_PX && u < right - MARGIN_PX && v > top + MARGIN_PX && v < bottom - MARGIN_PX,
                "{kind} seed {seed}: object at ({u:.0}, {v:.0}), crop {left:.0}..{right:.0} x {top:.0}..{bottom:.0}"
            );
            (lo, hi) = ((lo.0.min(u), lo.1.min(v)), (hi.0.max(u), hi.1.max(v)));
        }
        println!("{kind}: objects span u {:.0}..{:.0}, v {:.0}..{:.0} (crop {left:.0}..{right:.0} x {top:.0}..{bottom:.0})", lo.0, hi.0, lo.1, hi.1);
    }
}

/// An actor for the in-process loop that plays a fixed list of answers and keeps what it saw.
struct Scripted {
    answers: Vec<Result<Action, &'static str>>,
    seen: Vec<mcr::spaces::Proprio>,
}

impl mcr::control::Actor for Scripted {
    fn act(&mut self, obs: &mcr::spaces::Observation) -> Result<Action, mcr::control::ActorError> {
        self.seen.push(obs.proprio.clone());
        match self.answers.get(self.seen.len() - 1).copied() {
            Some(Ok(a)) => Ok(a),
            Some(Err("panic")) => panic!("the actor panics mid-episode"),
            Some(Err("sigterm")) => {
                signal_hook::low_level::raise(signal_hook::consts::SIGTERM).expect("raise");
                Err(mcr::control::ActorError::NoInput("raised SIGTERM"))
            }
            Some(Err(why)) => Err(mcr::control::ActorError::NoInput(why)),
            None => Err(mcr::control::ActorError::NoInput("no more answers")),
        }
    }
}

/// In-process episodes run on the robot's runtime: the actor sees the observation the control
/// step builds from joint-state messages, a non-finite action is refused by the filter and held,
/// a failed actor is held, and a panic in the actor ends the episode as an error (with the final
/// zero) instead of unwinding through the caller.
#[test]
fn in_process_episodes_run_on_the_control_runtime_with_its_holds_and_its_panic_guard() {
    use mcr::sim::episode::{run_episode, Driver, EpisodeError};
    let (spec, filter) = short_episodes();
    let right = Action {
        delta_position_m: Vector3::new(0.0, 0.01, 0.0),
        delta_rotation_rad: Vector3::zeros(),
        gripper: 0.0,
    };
    let nan = Action { delta_position_m: Vector3::new(f64::NAN, 0.0, 0.0), ..right };
    let mut actor = Scripted {
        answers: vec![
            Ok(right),
            Ok(right),
            Ok(nan),
            Err("nothing this step"),
            Ok(right),
            Ok(right),
        ],
        seen: Vec::new(),
    };
    let mut c = cell(TaskKind::Lift);
    let outcome = run_episode(&mut c, &spec(6), Driver::Observing(&mut actor), &filter, None)
        .expect("episode");
    assert_eq!(
        (outcome.steps, outcome.refused, outcome.actor_errors, outcome.ee_path.len()),
        (6, 1, 1, 6),
        "{outcome:?}"
    );
    // The observations are the joint-state path's: kinematics of the joints the message carried
    // (MuJoCo's own flange pose is from before its last physics step, up to 0.3 mm behind).
    for (p, flange) in actor.seen.iter().zip(&outcome.ee_path) {
        let fk = kinematics::forward(&p.joint_positions_rad).translation.vector;
        assert!(
            (fk - p.ee_position_m).norm() < 1e-12 && (fk - flange).norm() < 1e-3,
            "observed {:?}, flange at {flange:?}",
            p.ee_position_m
        );
    }
    let moved = |i: usize| (outcome.ee_path[i + 1] - outcome.ee_path[i]).y;
    assert!(moved(0) > 0.005, "a 1 cm step moved {:.2} mm", moved(0) * 1e3);
    // The refused and the failed step held the arm: it only settles (the arm lags its 10 mm
    // steps by about 2 mm), then stands.
    println!(
        "moved per step: {:?} mm",
        (0..5).map(|i| (moved(i) * 1e4).round() / 10.0).collect::<Vec<_>>()
    );
    assert!(
        moved(2).abs() < 0.003 && moved(3).abs() < 0.0005,
        "held steps moved {:.2} and {:.2} mm",
        moved(2) * 1e3,
        moved(3) * 1e3
    );

    let mut panicking =
        Scripted { answers: vec![Ok(right), Err("panic"), Ok(right)], seen: Vec::new() };
    let err = run_episode(&mut c, &spec(6), Driver::Observing(&mut panicking), &filter, None)
        .expect_err("a panicking actor");
    assert!(
        matches!(&err, EpisodeError::Runtime(m) if m.contains("panicked") && m.contains("the actor panics mid-episode")),
        "{err}"
    );
    assert_eq!(panicking.seen.len(), 2, "the loop ended at the panic");
}

/// An in-process episode's spec of `max_steps` on the shipped sim config, and its safety filter.
fn short_episodes(
) -> (impl Fn(usize) -> mcr::sim::episode::EpisodeSpec, mcr::robot::safety::SafetyFilter) {
    let setup =
        mcr::config::SimSetup::load(&repo().join("launch_configs/sim.toml")).expect("sim config");
    let filter = mcr::robot::safety::SafetyFilter::new(
        setup.limits.clone(),
        setup.workspace.clone(),
        mcr::robot::safety::Horizon::ONE_PERIOD,
    );
    let spec = move |max_steps| mcr::sim::episode::EpisodeSpec {
        start: Start::seed(3),
        period_s: PERIOD_S,
        max_steps,
        steps_after_success: 0,
        camera_rate_hz: 10.0,
        gripper: setup.config.gripper.clone(),
        view: None,
    };
    (spec, filter)
}

/// SIGTERM during an in-process episode ends the episode, not the process; after it, SIGTERM
/// ends the process as it always does (between episodes, while training). Run in a child of
/// this test binary, which the signal kills.
#[test]
fn a_signal_ends_an_in_process_episode_and_after_it_the_process() {
    use std::os::unix::process::ExitStatusExt;
    const NAME: &str = "sim::a_signal_ends_an_in_process_episode_and_after_it_the_process";
    if std::env::var_os("MCR_SIGNAL_CHILD").is_none() {
        let exe = std::env::current_exe().expect("test binary path");
        let out = std::process::Command::new(exe)
            .args(["--exact", NAME, "--nocapture", "--test-threads=1"])
            .env("MCR_SIGNAL_CHILD", "1")
            .output()
            .expect("the test binary runs");
        let said = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            said.contains("episode interrupted by signal 15"),
            "the episode did not end on the signal:\n{said}"
        );
        assert!(!said.contains("still alive"), "SIGTERM after the episode was ignored:\n{said}");
        assert_eq!(
            out.status.signal(),
            Some(signal_hook::consts::SIGTERM),
            "{:?}:\n{said}",
            out.status
        );
        return;
    }
    use mcr::sim::episode::{run_episode, Driver, EpisodeError};
    let (spec, filter) = short_episodes();
    let still = Action {
        delta_position_m: Vector3::zeros(),
        delta_rotation_rad: Vector3::zeros(),
        gripper: 0.0,
    };
    let mut actor = Scripted {
        answers: vec![Ok(still), Err("sigterm"), Ok(still), Ok(still)],
        seen: Vec::new(),
    };
    let mut c = cell(TaskKind::Lift);
    match run_episode(&mut c, &spec(4), Driver::Observing(&mut actor), &filter, None) {
        Err(EpisodeError::Interrupted(s)) => {
            println!("episode interrupted by signal {s} after {} steps", actor.seen.len())
        }
        other => panic!("expected an interrupted episode, got {other:?}"),
    }
    signal_hook::low_level::raise(signal_hook::consts::SIGTERM).expect("raise");
    std::thread::sleep(std::time::Duration::from_secs(2));
    println!("still alive 2 s after SIGTERM");
}

/// Rearrange until success or its time limit, with the expert's actions changed by `sabotage`
/// (given the action and the pot's height above where it started): where the failure went wrong.
fn sabotaged_rearrange(
    c: &mut Cell,
    seed: u64,
    mut sabotage: impl FnMut(Action, f64) -> Action,
) -> Option<Failure> {
    c.reset(Start::seed(seed));
    let start_z = c.task_object_position().z;
    let steps = (TaskKind::Rearrange.time_limit_s() / PERIOD_S) as usize;
    for _ in 0..steps {
        let a = sabotage(c.expert_action(PERIOD_S), c.task_object_position().z - start_z);
        c.step(&a, PERIOD_S);
        if c.success() {
            return None;
        }
    }
    Some(c.failure().expect("rearrange sorts its failures"))
}

#[test]
fn rearrange_failures_are_sorted_by_where_the_expert_was_made_to_go_wrong() {
    let mut c = cell(TaskKind::Rearrange);
    let still = |gripper| Action {
        delta_position_m: Vector3::zeros(),
        delta_rotation_rad: Vector3::zeros(),
        gripper,
    };
    let mut sorted = Vec::new();
    for seed in [0, 1] {
        // Each sabotage takes the rollout off the expert's path at one phase.
        let mut lifted = false;
        let mut holding = move |a: Action, up: f64| {
            lifted |= up > 0.03;
            // Once the pot has been carried, the release is refused: the hand stays shut.
            if lifted && a.gripper < 0.5 {
                still(1.0)
            } else {
                a
            }
        };
        let got = [
            ("the expert", sabotaged_rearrange(&mut c, seed, |a, _| a)),
            ("idle", sabotaged_rearrange(&mut c, seed, |_, _| still(0.0))),
            (
                "fingers shut from the start",
                sabotaged_rearrange(&mut c, seed, |a, _| Action { gripper: 1.0, ..a }),
            ),
            (
                "fingers kept open",
                sabotaged_rearrange(&mut c, seed, |a, _| Action { gripper: 0.0, ..a }),
            ),
            (
                "let go once lifted",
                sabotaged_rearrange(&mut c, seed, |a, up| {
                    if up > 0.04 {
                        Action { gripper: 0.0, ..a }
                    } else {
                        a
                    }
                }),
            ),
            ("never let go", sabotaged_rearrange(&mut c, seed, &mut holding)),
        ];
        println!("seed {seed}: {got:?}");
        sorted.push(got);
    }
    for got in sorted {
        let want = [
            None,
            Some(Failure::NeverReachesTheHandle),
            Some(Failure::ClosesOffTheBar),
            Some(Failure::NeverCloses),
            Some(Failure::DropsInCarry),
            Some(Failure::DoesNotLetGo),
        ];
        for ((what, failure), want) in got.iter().zip(want) {
            assert_eq!(*failure, want, "{what}");
        }
    }
}

/// The expert turning the tool by `after_close_rad` a period once it has closed the gripper.
struct TurningExpert {
    after_close_rad: f64,
    closed: bool,
}

impl mcr::sim::episode::Script for TurningExpert {
    fn next_action(&mut self, cell: &mut Cell) -> Result<Action, mcr::control::ActorError> {
        let mut a = cell.expert_action(PERIOD_S);
        self.closed |= a.gripper >= 0.5;
        if self.closed {
            a.delta_rotation_rad = Vector3::new(0.0, 0.0, self.after_close_rad);
        }
        Ok(a)
    }
}

/// An episode reports the turn the arm was commanded through the filter in the 3 s after the
/// first close: none from the rearrange expert (it turns before the grasp only), 30 periods' worth
/// from one made to turn on with the pot in the hand, and no figure when it never closes.
#[test]
fn episodes_report_the_turn_commanded_after_the_gripper_first_closed() {
    use mcr::sim::episode::{run_episode, Driver};
    let (spec, filter) = short_episodes();
    let steps = (TaskKind::Rearrange.time_limit_s() / PERIOD_S) as usize;
    let mut c = cell(TaskKind::Rearrange);
    let mut turned = |after_close_rad| {
        let mut script = TurningExpert { after_close_rad, closed: false };
        run_episode(&mut c, &spec(steps), Driver::Scripted(&mut script), &filter, None)
            .expect("episode")
            .turn_after_close_rad
    };
    let expert = turned(0.0).expect("the expert closes the gripper");
    assert!(expert < 1e-6, "the expert turned {expert} rad after closing");
    let spinning = turned(0.05).expect("it closes the gripper");
    assert!((spinning - 30.0 * 0.05).abs() < 1e-6, "turned {spinning} rad, made to turn 1.5");
    let mut idle = Scripted { answers: vec![Ok(Action::hold(0.0)); 40], seen: Vec::new() };
    let outcome = run_episode(&mut c, &spec(40), Driver::Observing(&mut idle), &filter, None)
        .expect("episode");
    assert_eq!(outcome.turn_after_close_rad, None, "it never closed");
}
