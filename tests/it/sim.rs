//! The MuJoCo stand-in: real physics and real rendering (EGL on the CPU).

use mcr::config::{read_toml, CameraCalibration, Home};
use mcr::robot::kinematics;
use mcr::sim::{Cell, Start, TaskKind};
use mcr::spaces::{Action, ImageFrame};
use nalgebra::Vector3;

use super::common::{mcr_ok, repo};

const PERIOD_S: f64 = 0.1;

fn cell(kind: TaskKind) -> Cell {
    let camera: CameraCalibration = read_toml(&repo().join("calib/d435i.toml")).expect("camera calibration");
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
        assert!((sim.translation.vector - dh.translation.vector).norm() < 1e-9, "position at {q:?}");
        assert!(sim.rotation.angle_to(&dh.rotation) < 1e-9, "orientation at {q:?}");
    }
}

/// Runs a task's expert on 20 seeds; it must succeed on at least 18 within `max_steps`.
fn expert_success_rate(kind: TaskKind, max_steps: usize) {
    let mut c = cell(kind);
    let results: Vec<Option<usize>> = (0..20).map(|seed| run_expert(&mut c, seed, max_steps)).collect();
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
            let action = Action { delta_position_m: delta, delta_rotation_rad: Vector3::zeros(), gripper: 0.0 };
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
    assert!(worst < 0.001, "end effector missed its commanded displacement by {:.1} mm", worst * 1e3);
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
        let dist: i32 = table.iter().zip(object).map(|(a, b)| (i32::from(*a) - i32::from(b)).abs()).sum();
        assert!(dist > 60, "{kind}: object pixel {object:?} at ({u}, {v}) looks like the table {table:?}");
        // Do the task: the object's old region changes, a far corner does not.
        run_expert(&mut c, 0, 300).unwrap_or_else(|| panic!("{kind} expert succeeds on seed 0"));
        let after = c.render().expect("renders");
        let near = region_diff(&before, &after, u.saturating_sub(8), v.saturating_sub(8), (u + 8).min(639), (v + 8).min(479));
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
        assert!((quarter - full * 0.25).norm() < 1e-3, "seed {seed}: full {full:?}, quarter {quarter:?}");
        offsets.push(full.norm());
    }
    assert!(offsets.iter().any(|&d| d > 0.05), "the full ranges should move the bag by centimetres: {offsets:?}");
    for bad in [0.0, -0.5, 1.5, f64::NAN] {
        assert!(Start::with_spread(0, bad).expect_err("out of range").contains("spread"));
    }
    // A demo at a narrow spread records it, and replays from it exactly.
    let dir = tempfile::tempdir().expect("tempdir");
    mcr_ok(&["collect", "--task", "lift", "--episodes", "1", "--spread", "0.25", "--out", dir.path().to_str().expect("utf-8")]);
    let file = dir.path().join("lift_01000.mcap");
    assert!((mcr::record::Episode::open(&file).expect("opens").meta.start_spread - 0.25).abs() < 1e-12, "the metadata should record spread 0.25");
    let out = mcr_ok(&["replay", file.to_str().expect("utf-8")]);
    assert!(out.contains("matches the recording") && out.contains("final object position error: 0.00 mm"), "{out}");
}

#[test]
fn the_safety_filter_keeps_the_fingertips_above_the_table() {
    // The repo's calibration: the tool length covers the stand-in's fingers.
    let setup = mcr::config::SimSetup::load(&repo().join("launch_configs/sim.toml")).expect("sim config");
    let tool = setup.workspace.tool_length_m;
    assert!(tool >= mcr::sim::scene::TCP_OFFSET_M, "calib/workspace.toml's tool is shorter than the stand-in's");
    // Drive straight down, hard, for 4 s from home. The lowest the fingertips were commanded to
    // and got to (the table top is z = 0; the pads touch it with the tips at about 5 mm).
    let tip = nalgebra::Point3::new(0.0, 0.0, tool);
    let lowest_tip = |workspace: mcr::robot::safety::Workspace| {
        let filter = mcr::robot::safety::SafetyFilter::new(setup.limits.clone(), workspace);
        let mut c = cell(TaskKind::Lift);
        c.reset(Start::seed(0));
        let down = Action { delta_position_m: Vector3::new(0.0, 0.0, -0.025), delta_rotation_rad: Vector3::zeros(), gripper: 0.0 };
        let (mut commanded, mut reached) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..40 {
            let cmd = filter.filter(&down, &c.joint_positions(), PERIOD_S).expect("finite");
            commanded = commanded.min((cmd.target_in_base * tip).z);
            c.step(&Action { delta_position_m: cmd.linear_m_s * PERIOD_S, delta_rotation_rad: cmd.angular_rad_s * PERIOD_S, gripper: 0.0 }, PERIOD_S);
            reached = reached.min((c.tool0_pose() * tip).z);
        }
        (commanded, reached)
    };
    let floor = setup.workspace.min_m[2];
    let (commanded, reached) = lowest_tip(setup.workspace.clone());
    let (flange_commanded, flange_reached) = lowest_tip(mcr::robot::safety::Workspace { tool_length_m: 0.0, ..setup.workspace.clone() });
    println!(
        "lowest fingertip, commanded / reached: tool bounded {:.1} / {:.1} mm (floor {:.1} mm); only the flange bounded {:.1} / {:.1} mm",
        commanded * 1e3,
        reached * 1e3,
        floor * 1e3,
        flange_commanded * 1e3,
        flange_reached * 1e3
    );
    assert!(commanded >= floor - 1e-6, "the filter commanded the fingertips to {commanded} m, below the floor {floor} m");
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
            let (u, v) = c.project(&c.task_object_position()).unwrap_or_else(|| panic!("{kind} seed {seed}: object out of the frame"));
            assert!(
                u > left + MARGIN_PX && u < right - MARGIN_PX && v > top + MARGIN_PX && v < bottom - MARGIN_PX,
                "{kind} seed {seed}: object at ({u:.0}, {v:.0}), crop {left:.0}..{right:.0} x {top:.0}..{bottom:.0}"
            );
            (lo, hi) = ((lo.0.min(u), lo.1.min(v)), (hi.0.max(u), hi.1.max(v)));
        }
        println!("{kind}: objects span u {:.0}..{:.0}, v {:.0}..{:.0} (crop {left:.0}..{right:.0} x {top:.0}..{bottom:.0})", lo.0, hi.0, lo.1, hi.1);
    }
}
