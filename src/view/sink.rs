//! The rerun side of a view (with the `rerun` feature): the recording, the static cell drawn
//! once, and each step, event, heat map and mask logged into the layout `view` describes.

use nalgebra::{Isometry3, Vector3};
use rerun::RecordingStream;

use super::*;
use crate::spaces::JOINT_NAMES;

/// The recording and what it has drawn already.
pub struct Logger {
    rec: RecordingStream,
    scene: CellLayout,
    last_frame_seq: Option<u64>,
    crop: crate::policy::preprocess::Preprocessor,
    attention: Option<SharedAttention>,
}

fn failed(e: impl std::fmt::Display) -> ViewError {
    ViewError::Log(e.to_string())
}

impl Logger {
    pub fn open(target: &Target, name: &str, scene: &CellLayout) -> Result<Logger, ViewError> {
        let builder = rerun::RecordingStreamBuilder::new("mcr").recording_name(name);
        let opened = match target {
            Target::Spawn => builder.spawn().map_err(|e| e.to_string()),
            Target::Connect(None) => builder.connect_grpc().map_err(|e| e.to_string()),
            Target::Connect(Some(url)) => {
                builder.connect_grpc_opts(url.clone()).map_err(|e| e.to_string())
            }
            Target::Save(path) => builder.save(path).map_err(|e| e.to_string()),
            Target::Serve => builder.serve_grpc().map_err(|e| e.to_string()),
        };
        let rec = opened.map_err(|why| ViewError::Open { target: target.clone(), why })?;
        let logger = Logger {
            rec,
            scene: scene.clone(),
            last_frame_seq: None,
            crop: scene.encoder_crop(),
            attention: None,
        };
        logger.draw_scene()?;
        Ok(logger)
    }

    pub fn attend(&mut self, attention: Option<SharedAttention>) {
        self.attention = attention;
    }

    pub fn run(mut self, rx: &crossbeam_channel::Receiver<Entry>) -> Result<(), ViewError> {
        for entry in rx {
            match entry {
                Entry::Step(s) => self.step(&s)?,
                Entry::Event { step, stamp_ns, level, text } => {
                    self.event(step, stamp_ns, level, &text)?
                }
                Entry::Close => break,
            }
        }
        self.finish()
    }

    /// Everything logged reaches the file or the viewer.
    pub fn finish(self) -> Result<(), ViewError> {
        self.rec.flush_blocking().map_err(failed)
    }

    fn draw_scene(&self) -> Result<(), ViewError> {
        let rec = &self.rec;
        rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP()).map_err(failed)?;
        rec.log_static(
            "encoder/crop/mask",
            &rerun::AnnotationContext::new([(
                1,
                "gripper and task objects",
                rerun::Rgba32::from_rgb(40, 255, 40),
            )]),
        )
        .map_err(failed)?;
        for (path, names) in SERIES {
            rec.log_static(path, &rerun::SeriesLines::new().with_names(names.iter().copied()))
                .map_err(failed)?;
        }
        let w = &self.scene.workspace;
        let centre = [
            (w.min_m[0] + w.max_m[0]) / 2.0,
            (w.min_m[1] + w.max_m[1]) / 2.0,
            (w.min_m[2] + w.max_m[2]) / 2.0,
        ]
        .map(|v| v as f32);
        let half = [
            (w.max_m[0] - w.min_m[0]) / 2.0,
            (w.max_m[1] - w.min_m[1]) / 2.0,
            (w.max_m[2] - w.min_m[2]) / 2.0,
        ]
        .map(|v| v as f32);
        rec.log_static(
            "world/workspace",
            &rerun::Boxes3D::from_centers_and_half_sizes([centre], [half])
                .with_labels(["workspace (flange and fingertips)"]),
        )
        .map_err(failed)?;
        let c = &self.scene.camera;
        let [x, y, z, qw] = [
            c.base_from_camera_rotation_xyzw[0],
            c.base_from_camera_rotation_xyzw[1],
            c.base_from_camera_rotation_xyzw[2],
            c.base_from_camera_rotation_xyzw[3],
        ];
        rec.log_static(
            "world/camera",
            &rerun::Transform3D::from_translation_rotation(
                c.base_from_camera_translation_m.map(|v| v as f32),
                rerun::Quaternion::from_xyzw([x, y, z, qw].map(|v| v as f32)),
            ),
        )
        .map_err(failed)?;
        rec.log_static(
            "world/camera/image",
            &rerun::Pinhole::from_focal_length_and_resolution(
                [c.fx as f32, c.fy as f32],
                [c.width as f32, c.height as f32],
            )
            .with_principal_point([c.cx as f32, c.cy as f32])
            .with_camera_xyz(rerun::components::ViewCoordinates::RDF)
            .with_image_plane_distance(0.2),
        )
        .map_err(failed)
    }

    fn at(&self, step: u64, stamp_ns: i64) {
        self.rec.set_time_sequence("step", step as i64);
        self.rec.set_timestamp_nanos_since_epoch("stamp", stamp_ns);
    }

    /// One value per named dimension of a [`SERIES`] group: one plot, a line per name.
    fn series(&self, path: &str, values: &[f64]) -> Result<(), ViewError> {
        self.rec.log(path, &rerun::Scalars::new(values.iter().copied())).map_err(failed)
    }

    pub fn event(
        &self,
        step: u64,
        stamp_ns: i64,
        level: Level,
        text: &str,
    ) -> Result<(), ViewError> {
        self.at(step, stamp_ns);
        let level = match level {
            Level::Info => rerun::TextLogLevel::INFO,
            Level::Warn => rerun::TextLogLevel::WARN,
            Level::Error => rerun::TextLogLevel::ERROR,
        };
        self.rec.log("events", &rerun::TextLog::new(text).with_level(level)).map_err(failed)
    }

    pub fn step(&mut self, s: &StepView) -> Result<(), ViewError> {
        self.at(s.step, s.stamp_ns);
        match &s.frame {
            Some(Frame::Live(r)) if self.last_frame_seq != Some(r.seq) => {
                self.last_frame_seq = Some(r.seq);
                // Features from an encoder host have no picture to show.
                if let crate::spaces::Sight::Frame(frame) = &r.msg.sight {
                    self.frame(frame, None)?;
                }
            }
            Some(Frame::Recorded(frame, jpeg)) => self.frame(frame, jpeg.as_deref())?,
            _ => {}
        }
        if let Some(q) = &s.joints {
            self.arm(q, s.command.as_ref().map(|c| c.0))?;
            self.series("proprio/joints", q)?;
            self.series(
                "proprio/flange",
                crate::robot::kinematics::forward(q).translation.vector.as_slice(),
            )?;
        }
        if let Some(g) = s.gripper {
            self.series("proprio/gripper", &[g])?;
        }
        if let Some(p) = s.object {
            self.rec
                .log(
                    "world/object",
                    &rerun::Points3D::new([p.map(|v| v as f32)])
                        .with_radii([0.02f32])
                        .with_labels(["task object"]),
                )
                .map_err(failed)?;
        }
        if let Some(a) = &s.action {
            let (p, r) = (a.delta_position_m, a.delta_rotation_rad);
            self.series("action", &[p.x, p.y, p.z, r.x, r.y, r.z, a.gripper])?;
        }
        if let Some((linear, angular, gripper)) = &s.command {
            self.series("command/linear", linear.as_slice())?;
            self.series("command/angular", angular.as_slice())?;
            if let Some(g) = gripper {
                self.series("command/gripper", &[*g])?;
            }
        }
        let clamps = [
            (s.clamps.speed, "speed"),
            (s.clamps.workspace, "workspace"),
            (s.clamps.joint_speed, "joint speed"),
            (s.clamps.joint_limit, "joint limit"),
            (s.clamps.singularity, "singularity"),
        ];
        let clamped: Vec<&str> =
            clamps.iter().filter(|(on, _)| *on).map(|(_, name)| *name).collect();
        if !clamped.is_empty() {
            self.event(
                s.step,
                s.stamp_ns,
                Level::Info,
                &format!("the safety filter clamped: {}", clamped.join(", ")),
            )?;
        }
        if let Some((kind, why)) = &s.hold {
            self.event(s.step, s.stamp_ns, Level::Warn, &format!("hold ({kind}): {why}"))?;
        }
        if let (Some(age), Some(inference)) = (s.image_age_ms, s.inference_ms) {
            self.series("timing", &[age, inference, s.period_ms.unwrap_or(f64::NAN)])?;
        }
        Ok(())
    }

    /// The frame as JPEG in the camera's pinhole, and the crop the encoder sees.
    fn frame(&mut self, frame: &ImageFrame, recorded_jpeg: Option<&[u8]>) -> Result<(), ViewError> {
        let rgb = crate::policy::preprocess::to_packed_rgb(frame).map_err(failed)?;
        let jpeg = match recorded_jpeg {
            Some(bytes) => bytes.to_vec(),
            None => {
                let mut jpeg = Vec::new();
                jpeg_encoder::Encoder::new(&mut jpeg, 85)
                    .encode(
                        &rgb,
                        frame.width as u16,
                        frame.height as u16,
                        jpeg_encoder::ColorType::Rgb,
                    )
                    .map_err(failed)?;
                jpeg
            }
        };
        self.rec
            .log(
                "world/camera/image",
                &rerun::EncodedImage::from_file_contents(jpeg)
                    .with_media_type(rerun::MediaType::JPEG),
            )
            .map_err(failed)?;
        let crop = self.crop.crop_rgb(frame.width, frame.height, &rgb).map_err(failed)?;
        self.rec
            .log("encoder/crop", &rerun::Image::from_rgb24(crop.rgb, [crop.width, crop.height]))
            .map_err(failed)?;
        let Some(attention) = &self.attention else { return Ok(()) };
        let heat =
            attention.lock().unwrap_or_else(std::sync::PoisonError::into_inner).heatmap(frame);
        match heat {
            Ok(heat) => self.heatmap(&heat),
            // The picture lacks its overlay; the loop and the rest of the view go on.
            Err(why) => self
                .rec
                .log(
                    "events",
                    &rerun::TextLog::new(format!("no Grad-CAM for this frame: {why}"))
                        .with_level(rerun::TextLogLevel::WARN),
                )
                .map_err(failed),
        }
    }

    /// A 224² map (heat or mask) sampled onto the drawn crop's side (nearest): the LfS net's
    /// crop is drawn at its 84², every other family's at 224².
    fn on_crop<T: Copy>(&self, map: &[T], what: &str) -> Result<(Vec<T>, u32), ViewError> {
        let grid = crate::policy::preprocess::CROP;
        if map.len() != (grid * grid) as usize {
            return Err(ViewError::Log(format!(
                "a {what} must be {grid}² values, not {}",
                map.len()
            )));
        }
        let side = self.crop.side();
        let at = |c: u32| ((c * grid + grid / 2) / side).min(grid - 1);
        let sampled = (0..side)
            .flat_map(|y| (0..side).map(move |x| (x, y)))
            .map(|(x, y)| map[(at(y) * grid + at(x)) as usize])
            .collect();
        Ok((sampled, side))
    }

    /// A heat map over the crop, red with its heat as opacity.
    pub fn heatmap(&self, heat: &[f32]) -> Result<(), ViewError> {
        let (heat, side) = self.on_crop(heat, "heat map")?;
        let rgba: Vec<u8> = heat
            .iter()
            .flat_map(|h| [255, 0, 0, (h.clamp(0.0, 1.0) * 0.6 * 255.0) as u8])
            .collect();
        self.rec
            .log(
                "encoder/crop/gradcam",
                &rerun::Image::from_rgba32(rgba, [side, side]).with_draw_order(1.0),
            )
            .map_err(failed)
    }

    /// A mask over the crop, as class 1 of the annotation context.
    pub fn mask(&self, mask: &[bool]) -> Result<(), ViewError> {
        let (mask, side) = self.on_crop(mask, "mask")?;
        let classes: Vec<u8> = mask.iter().map(|&m| u8::from(m)).collect();
        let format = rerun::datatypes::ImageFormat::segmentation(
            [side, side],
            rerun::datatypes::ChannelDatatype::U8,
        );
        let image =
            rerun::SegmentationImage::new(classes, format).with_opacity(0.35).with_draw_order(2.0);
        self.rec.log("encoder/crop/mask", &image).map_err(failed)
    }

    pub fn series_at(
        &self,
        path: &str,
        step: u64,
        stamp_ns: i64,
        values: &[f64],
    ) -> Result<(), ViewError> {
        self.at(step, stamp_ns);
        self.series(path, values)
    }

    /// The arm's frames base → joints → flange → fingertips, and the commanded velocity.
    fn arm(&self, q: &[f64; 6], linear: Option<Vector3<f64>>) -> Result<(), ViewError> {
        let frames = crate::robot::kinematics::joint_frames(q);
        let flange: Isometry3<f64> = frames[6];
        let tips = flange * nalgebra::Point3::new(0.0, 0.0, self.scene.workspace.tool_length_m);
        let mut points: Vec<[f32; 3]> =
            frames.iter().map(|f| f.translation.vector.map(|v| v as f32).into()).collect();
        points.push(tips.coords.map(|v| v as f32).into());
        self.rec
            .log("world/arm", &rerun::LineStrips3D::new([points.clone()]).with_radii([0.01f32]))
            .map_err(failed)?;
        self.rec
            .log("world/arm/frames", &rerun::Points3D::new(points).with_radii([0.015f32]))
            .map_err(failed)?;
        let origin: [f32; 3] = flange.translation.vector.map(|v| v as f32).into();
        let v: [f32; 3] = linear.unwrap_or_else(Vector3::zeros).map(|v| v as f32).into();
        self.rec
            .log("world/command", &rerun::Arrows3D::from_vectors([v]).with_origins([origin]))
            .map_err(failed)
    }
}

/// The time series, one plot each, and the names of their lines in the order logged.
const SERIES: [(&str, &[&str]); 8] = [
    ("proprio/joints", &JOINT_NAMES),
    ("proprio/flange", &["x", "y", "z"]),
    ("proprio/gripper", &["gripper"]),
    ("action", &["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]),
    ("command/linear", &["x", "y", "z"]),
    ("command/angular", &["x", "y", "z"]),
    ("command/gripper", &["gripper"]),
    ("timing", &["image_age_ms", "inference_ms", "period_ms"]),
];
