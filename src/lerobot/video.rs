//! Frames of a LeRobot video by timestamp, decoded by FFmpeg's own libraries (Debian's: AV1
//! through dav1d, H.264, HEVC), selected the way LeRobot's decoder selects them: seek to the key
//! frame at or before the first timestamp asked for, decode forward until the last, and give
//! each timestamp the decoded frame nearest to it, which must lie within the tolerance.
//!
//! Memory is bounded per frame: only the best candidate of each timestamp is kept as rgb8, and a
//! stream whose frames exceed [`MAX_PIXELS`] is refused before anything is decoded.

use std::path::Path;
use std::sync::Once;

use crate::policy::PackedRgb;

/// LeRobot's `tolerance_s` (`LeRobotDataset(..., tolerance_s=1e-4)`).
pub const TOLERANCE_S: f64 = 1e-4;
/// Timestamps closer than this are decoded in one pass; farther apart, the decoder seeks again.
const RESEEK_GAP_S: f64 = 0.25;
/// Frames larger than 8K UHD are refused: a camera stream this size is a corrupt header.
pub const MAX_PIXELS: u64 = 7680 * 4320;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("cannot open the video: {0}")]
    Open(String),
    #[error("no video stream in the file")]
    NoStream,
    #[error("its frames are {width}x{height}: empty, or more than the {MAX_PIXELS} pixels a frame may have")]
    TooBig { width: u32, height: u32 },
    #[error("decoding failed near {timestamp:.4} s: {why}; the file is damaged or cut short")]
    Decode { timestamp: f64, why: String },
    #[error("no frame within {TOLERANCE_S} s of {timestamp:.4} s into the file ({}): its timestamps and the data's disagree, or the file is cut short", nearest(*.distance))]
    Missing { timestamp: f64, distance: f64 },
}

fn nearest(distance: f64) -> String {
    if distance.is_finite() {
        format!("the nearest is {distance:.4} s away")
    } else {
        "none decoded from there on".to_owned()
    }
}

fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Errors come back as values; FFmpeg's own stderr lines would only repeat them.
        ffmpeg_next::util::log::set_level(ffmpeg_next::util::log::Level::Fatal);
        let _ = ffmpeg_next::init();
    });
}

/// The frames of `path` nearest each of `timestamps` (seconds in the file's own clock, any order),
/// as rgb8, in the order asked.
pub fn frames_at(path: &Path, timestamps: &[f64]) -> Result<Vec<PackedRgb>, VideoError> {
    init();
    if timestamps.is_empty() {
        return Ok(Vec::new());
    }
    let mut input =
        ffmpeg_next::format::input(&path).map_err(|e| VideoError::Open(e.to_string()))?;
    let stream =
        input.streams().best(ffmpeg_next::media::Type::Video).ok_or(VideoError::NoStream)?;
    let index = stream.index();
    let time_base = f64::from(stream.time_base());
    let mut context = ffmpeg_next::codec::context::Context::from_parameters(stream.parameters())
        .map_err(|e| VideoError::Open(e.to_string()))?;
    // One thread: the pre-training loader runs beside libtorch, and LeRobot's frames are small.
    context.set_threading(ffmpeg_next::codec::threading::Config {
        kind: ffmpeg_next::codec::threading::Type::Frame,
        count: 1,
        ..Default::default()
    });
    let mut decoder = context.decoder().video().map_err(|e| VideoError::Open(e.to_string()))?;
    let (width, height) = (decoder.width(), decoder.height());
    if u64::from(width) * u64::from(height) > MAX_PIXELS || width == 0 || height == 0 {
        return Err(VideoError::TooBig { width, height });
    }
    // Only a frame within the tolerance of a timestamp can be its answer, so only those are
    // converted; the others leave just their distance, for the error that none was close.
    let mut nearest = vec![f64::INFINITY; timestamps.len()];
    let mut chosen: Vec<Option<PackedRgb>> = vec![None; timestamps.len()];
    let mut scaler: Option<ffmpeg_next::software::scaling::Context> = None;
    let mut frame = ffmpeg_next::frame::Video::empty();
    let mut rgb_frame = ffmpeg_next::frame::Video::empty();
    // Each decoded frame's time, once it has been offered to every timestamp.
    let mut take = |frame: &ffmpeg_next::frame::Video| -> Result<Option<f64>, VideoError> {
        let Some(pts) = frame.timestamp().or(frame.pts()) else { return Ok(None) };
        let ts = pts as f64 * time_base;
        let mut converted: Option<PackedRgb> = None;
        for ((near, slot), &q) in nearest.iter_mut().zip(chosen.iter_mut()).zip(timestamps) {
            let d = (ts - q).abs();
            if d >= *near {
                continue;
            }
            *near = d;
            if d < TOLERANCE_S {
                if converted.is_none() {
                    converted = Some(
                        to_rgb(frame, &mut scaler, &mut rgb_frame)
                            .map_err(|why| VideoError::Decode { timestamp: ts, why })?,
                    );
                }
                *slot = converted.clone();
            }
        }
        Ok(Some(ts))
    };
    // Timestamps far apart are reached by seeking again rather than decoding every frame
    // between them (LeRobot writes a key frame every 2 frames); the frames chosen are the same.
    let mut sorted: Vec<f64> = timestamps.to_vec();
    sorted.sort_by(f64::total_cmp);
    let mut runs: Vec<(f64, f64)> = Vec::new();
    for &t in &sorted {
        match runs.last_mut() {
            Some((_, end)) if t - *end <= RESEEK_GAP_S => *end = t,
            _ => runs.push((t, t)),
        }
    }
    for (first, last) in runs {
        let decode_err = |why: String| VideoError::Decode { timestamp: first, why };
        // Seek to the key frame at or before `first`. A demuxer may pick one whose decoding time
        // is before `first` but whose display time is after it (B-frames: FFmpeg 5.1's mp4
        // reader in HEVC); then the first frame out is too late, and the seek goes back further.
        let mut back = 0.0;
        loop {
            let start = (first - back).max(0.0);
            // avformat_seek_file with stream -1 counts in AV_TIME_BASE (µs).
            let target = (start * f64::from(ffmpeg_next::ffi::AV_TIME_BASE)).floor() as i64;
            input.seek(target, ..target).map_err(|e| decode_err(format!("seek: {e}")))?;
            decoder.flush();
            let mut started: Option<f64> = None;
            let mut done = false;
            for (s, packet) in input.packets() {
                if s.index() != index {
                    continue;
                }
                decoder.send_packet(&packet).map_err(|e| decode_err(e.to_string()))?;
                while decoder.receive_frame(&mut frame).is_ok() {
                    if let Some(ts) = take(&frame)? {
                        started.get_or_insert(ts);
                        done = ts >= last;
                    }
                    if done {
                        break;
                    }
                }
                if done {
                    break;
                }
            }
            if !done {
                // End of file: the frames the decoder still holds.
                decoder.send_eof().map_err(|e| decode_err(e.to_string()))?;
                while decoder.receive_frame(&mut frame).is_ok() {
                    if let Some(ts) = take(&frame)? {
                        started.get_or_insert(ts);
                        if ts >= last {
                            break;
                        }
                    }
                }
            }
            let late = started.is_some_and(|t| t > first + TOLERANCE_S);
            if !late || start == 0.0 {
                break;
            }
            back = if back == 0.0 { 0.5 } else { back * 4.0 };
        }
    }
    chosen
        .into_iter()
        .zip(nearest)
        .zip(timestamps)
        .map(|((slot, distance), &timestamp)| {
            slot.ok_or(VideoError::Missing { timestamp, distance })
        })
        .collect()
}

/// A decoded frame as packed rgb8 (swscale, bilinear: PyAV's `to_ndarray(format="rgb24")`).
fn to_rgb(
    frame: &ffmpeg_next::frame::Video,
    scaler: &mut Option<ffmpeg_next::software::scaling::Context>,
    out: &mut ffmpeg_next::frame::Video,
) -> Result<PackedRgb, String> {
    let (w, h) = (frame.width(), frame.height());
    if u64::from(w) * u64::from(h) > MAX_PIXELS {
        return Err(format!("a {w}x{h} frame"));
    }
    let fits = scaler.as_ref().is_some_and(|s| {
        s.input().width == w && s.input().height == h && s.input().format == frame.format()
    });
    if !fits {
        *scaler = Some(
            ffmpeg_next::software::scaling::Context::get(
                frame.format(),
                w,
                h,
                ffmpeg_next::format::Pixel::RGB24,
                w,
                h,
                ffmpeg_next::software::scaling::Flags::BILINEAR,
            )
            .map_err(|e| format!("no conversion from {:?} to rgb24: {e}", frame.format()))?,
        );
    }
    scaler.as_mut().ok_or("no scaler")?.run(frame, out).map_err(|e| e.to_string())?;
    let (stride, row) = (out.stride(0), w as usize * 3);
    let data = out.data(0);
    let mut rgb = Vec::with_capacity(row * h as usize);
    for y in 0..h as usize {
        rgb.extend_from_slice(&data[y * stride..y * stride + row]);
    }
    Ok(PackedRgb { width: w, height: h, rgb })
}
