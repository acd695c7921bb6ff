//! Scene variation for pre-training data (`mcr dataset`): per-episode object colours, visual
//! distractors, lighting, table colour and a small camera-pose jitter, all drawn from one seed.
//!
//! Every change is visual only (distractors do not collide), so physics, the scripted experts
//! and the success checks are those of the plain task, and an episode still replays from its
//! seed in the plain cell. Task objects keep their sizes: the experts' grasps and the success
//! checks are built on them.

use std::fmt::Write;

use nalgebra::{UnitQuaternion, Vector3};

use super::scene::Look;
use crate::config::CameraCalibration;
use crate::rng::Rng;

/// How far the camera may sit from its calibrated pose.
const CAMERA_SHIFT_M: f64 = 0.015;
const CAMERA_TURN_RAD: f64 = 0.025;
/// Where distractors may stand: the table around the tasks' start regions, not on them.
const TABLE_X_M: (f64, f64) = (0.22, 0.78);
const TABLE_Y_M: (f64, f64) = (-0.32, 0.55);
const TASK_REGION_X_M: (f64, f64) = (0.34, 0.62);
const TASK_REGION_Y_M: (f64, f64) = (-0.14, 0.44);

/// One episode's look, drawn from a seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Variation {
    pub seed: u64,
    look: Look,
    camera_shift_m: Vector3<f64>,
    camera_turn_rad: Vector3<f64>,
    /// Per task-object colour: how far each geom's colour moves toward a random one.
    tint_seed: u64,
    distractors: Vec<Distractor>,
}

#[derive(Debug, Clone, PartialEq)]
struct Distractor {
    shape: &'static str,
    position: [f64; 2],
    size_m: f64,
    rgb: [f64; 3],
}

fn random_rgb(rng: &mut Rng) -> [f64; 3] {
    [rng.unit(), rng.unit(), rng.unit()]
}

impl Variation {
    pub fn draw(seed: u64) -> Variation {
        // Mixed so that consecutive seeds give unrelated looks.
        let mut rng = Rng::new(seed ^ 0x5DEE_CE66_D1CE_4E5B);
        let base = Look::default();
        let look = Look {
            headlight_ambient: rng.around(0.42, 0.15),
            headlight_diffuse: rng.around(0.5, 0.2),
            light_position_m: [rng.around(0.5, 0.3), rng.around(0.0, 0.4), rng.around(2.0, 0.3)],
            light_diffuse: rng.around(0.5, 0.2),
            table_rgb: base.table_rgb.map(|c| (c + rng.around(0.0, 0.1)).clamp(0.05, 0.95)),
        };
        let camera_shift_m = Vector3::new(
            rng.around(0.0, CAMERA_SHIFT_M),
            rng.around(0.0, CAMERA_SHIFT_M),
            rng.around(0.0, CAMERA_SHIFT_M),
        );
        let camera_turn_rad = Vector3::new(
            rng.around(0.0, CAMERA_TURN_RAD),
            rng.around(0.0, CAMERA_TURN_RAD),
            rng.around(0.0, CAMERA_TURN_RAD),
        );
        let tint_seed = (rng.unit() * u64::MAX as f64) as u64;
        let count = (rng.unit() * 4.0) as usize;
        let mut distractors = Vec::with_capacity(count);
        for _ in 0..count {
            // Rejection sampling, bounded: the band around the task region is most of the table.
            let position = (0..32)
                .map(|_| {
                    [
                        rng.around(
                            (TABLE_X_M.0 + TABLE_X_M.1) / 2.0,
                            (TABLE_X_M.1 - TABLE_X_M.0) / 2.0,
                        ),
                        rng.around(
                            (TABLE_Y_M.0 + TABLE_Y_M.1) / 2.0,
                            (TABLE_Y_M.1 - TABLE_Y_M.0) / 2.0,
                        ),
                    ]
                })
                .find(|[x, y]| {
                    !(TASK_REGION_X_M.0..=TASK_REGION_X_M.1).contains(x)
                        || !(TASK_REGION_Y_M.0..=TASK_REGION_Y_M.1).contains(y)
                });
            let shape = ["box", "sphere", "cylinder", "capsule"][(rng.unit() * 4.0) as usize % 4];
            let size_m = rng.around(0.025, 0.012);
            let rgb = random_rgb(&mut rng);
            if let Some(position) = position {
                distractors.push(Distractor { shape, position, size_m, rgb });
            }
        }
        Variation { seed, look, camera_shift_m, camera_turn_rad, tint_seed, distractors }
    }

    pub fn look(&self) -> &Look {
        &self.look
    }

    /// The calibrated camera, nudged: a camera mount is never where the calibration says to
    /// the millimetre, and encoders should not depend on it.
    pub fn camera(&self, calibrated: &CameraCalibration) -> CameraCalibration {
        let [x, y, z, w] = calibrated.base_from_camera_rotation_xyzw;
        let q = UnitQuaternion::from_scaled_axis(self.camera_turn_rad)
            * UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let t = Vector3::from(calibrated.base_from_camera_translation_m) + self.camera_shift_m;
        CameraCalibration {
            base_from_camera_translation_m: [t.x, t.y, t.z],
            base_from_camera_rotation_xyzw: [q.i, q.j, q.k, q.w],
            ..calibrated.clone()
        }
    }

    /// The task's bodies with every geom colour moved part of the way toward a random colour,
    /// and the distractors appended.
    pub fn objects(&self, task_mjcf: &str) -> String {
        let mut rng = Rng::new(self.tint_seed);
        let mut out = String::with_capacity(task_mjcf.len() + 256 * self.distractors.len());
        let mut rest = task_mjcf;
        while let Some(at) = rest.find("rgba=\"") {
            let (head, tail) = rest.split_at(at + 6);
            out.push_str(head);
            let end = tail.find('"').unwrap_or(tail.len());
            let values: Vec<f64> =
                tail[..end].split_whitespace().filter_map(|v| v.parse().ok()).collect();
            let mix = rng.around(0.35, 0.25);
            let target = random_rgb(&mut rng);
            if let [r, g, b, a] = values[..] {
                let c = [r, g, b]
                    .iter()
                    .zip(target)
                    .map(|(c, t)| c + (t - c) * mix)
                    .collect::<Vec<_>>();
                let _ = write!(out, "{:.3} {:.3} {:.3} {a}", c[0], c[1], c[2]);
            } else {
                out.push_str(&tail[..end]);
            }
            rest = &tail[end..];
        }
        out.push_str(rest);
        for (i, d) in self.distractors.iter().enumerate() {
            let s = d.size_m;
            let (size, z) = match d.shape {
                "box" => (format!("{s} {} {s}", s * 0.7), s),
                "sphere" => (format!("{s}"), s),
                "cylinder" => (format!("{s} {}", s * 0.8), s * 0.8),
                _ => (format!("{} {s}", s * 0.5), s * 0.5),
            };
            let [r, g, b] = d.rgb;
            let _ = writeln!(
                out,
                r#"<geom name="distractor{i}" class="visual" type="{}" pos="{} {} {z}" size="{size}" rgba="{r:.3} {g:.3} {b:.3} 1"/>"#,
                d.shape, d.position[0], d.position[1]
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn calibration() -> CameraCalibration {
        CameraCalibration {
            frame_id: "cam".into(),
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
            base_from_camera_translation_m: [1.0, 0.13, 0.55],
            base_from_camera_rotation_xyzw: [-0.6532815, -0.6532815, 0.2705981, 0.2705981],
        }
    }

    #[test]
    fn a_seed_always_draws_the_same_look_and_seeds_differ() {
        assert_eq!(Variation::draw(7), Variation::draw(7));
        assert_ne!(Variation::draw(7).look, Variation::draw(8).look);
    }

    #[test]
    fn the_camera_moves_a_little_and_keeps_its_intrinsics() {
        for seed in 0..50 {
            let v = Variation::draw(seed);
            let (cal, moved) = (calibration(), v.camera(&calibration()));
            let shift = (Vector3::from(moved.base_from_camera_translation_m)
                - Vector3::from(cal.base_from_camera_translation_m))
            .norm();
            assert!(shift <= CAMERA_SHIFT_M * 3f64.sqrt() + 1e-12, "seed {seed}: moved {shift} m");
            let q = |c: &CameraCalibration| {
                let [x, y, z, w] = c.base_from_camera_rotation_xyzw;
                UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
            };
            assert!(q(&moved).angle_to(&q(&cal)) <= CAMERA_TURN_RAD * 3f64.sqrt() + 1e-9);
            assert_eq!((moved.fx, moved.width), (cal.fx, cal.width));
        }
    }

    #[test]
    fn colours_change_but_the_bodies_do_not_and_distractors_stay_off_the_task_region() {
        let mjcf = r#"<body name="bag"><geom name="bag" type="box" size="0.02 0.03 0.02" rgba="0.75 0.6 0.3 1"/></body>"#;
        let mut distractors = 0;
        for seed in 0..40 {
            let v = Variation::draw(seed);
            let out = v.objects(mjcf);
            assert!(
                out.starts_with(
                    r#"<body name="bag"><geom name="bag" type="box" size="0.02 0.03 0.02" rgba=""#
                ),
                "{out}"
            );
            assert!(!out.contains(r#"rgba="0.75 0.6 0.3 1""#), "seed {seed} kept the colour");
            for d in &v.distractors {
                let [x, y] = d.position;
                assert!(
                    !((TASK_REGION_X_M.0..=TASK_REGION_X_M.1).contains(&x)
                        && (TASK_REGION_Y_M.0..=TASK_REGION_Y_M.1).contains(&y)),
                    "seed {seed}: distractor at {x}, {y}"
                );
            }
            distractors += v.distractors.len();
            assert_eq!(
                out.matches("class=\"visual\"").count(),
                v.distractors.len(),
                "distractors are visual only"
            );
        }
        assert!(distractors > 20, "about 1.5 distractors per scene, got {distractors} in 40");
    }
}
