//! Camera frame → encoder input, exactly as MCR was trained (R3M lineage): resize the shorter
//! side to 256 (bilinear, antialiased like PIL), centre-crop 224, scale to [0, 1], ImageNet
//! normalise, channels first.
//!
//! Checks the frame before touching it: an unknown encoding or a buffer that does not match
//! `height × step` is an error naming both. Pure CPU code; no libtorch.

use std::borrow::Cow;

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

use crate::spaces::ImageFrame;

/// The identity of this preprocessing, carried with features computed on another host: a head
/// may use features only if they were preprocessed as its training frames were. Change it with
/// any change to what this file computes.
pub const VERSION: &str = "short256-crop224-imagenet/1";
/// Side of the square the encoder sees.
pub const CROP: u32 = 224;
/// The shorter side after the first resize.
pub const RESIZE_SHORT: u32 = 256;
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A frame mcr refused to use.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("image encoding {0:?} is not supported; expected rgb8, bgr8, rgba8 or bgra8 (set the camera's color format to RGB8)")]
    Encoding(String),
    #[error("{encoding} image of {width}x{height} with step {step}: expected {expected} bytes (height × step) with step ≥ {min_step}, got {got}")]
    Size {
        encoding: String,
        width: u32,
        height: u32,
        step: u32,
        min_step: u32,
        expected: usize,
        got: usize,
    },
}

/// Channel order of an accepted encoding.
#[derive(Debug, Clone, Copy)]
struct Layout {
    channels: usize,
    /// Index of red, green, blue within a pixel.
    rgb: [usize; 3],
}

fn layout(encoding: &str) -> Option<Layout> {
    Some(match encoding {
        "rgb8" => Layout { channels: 3, rgb: [0, 1, 2] },
        "bgr8" => Layout { channels: 3, rgb: [2, 1, 0] },
        "rgba8" => Layout { channels: 4, rgb: [0, 1, 2] },
        "bgra8" => Layout { channels: 4, rgb: [2, 1, 0] },
        _ => return None,
    })
}

/// A compressed image (a camera's JPEG, a recorded frame or mask) decoded with the decoder's
/// own bounds on its size and allocation, so a header that claims a huge image fails before
/// memory is taken for it.
pub fn decode_bounded(
    data: &[u8],
    format: image::ImageFormat,
    max_width: u32,
    max_height: u32,
) -> image::ImageResult<image::DynamicImage> {
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(max_width);
    limits.max_image_height = Some(max_height);
    limits.max_alloc = Some(256 << 20);
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(data), format);
    reader.limits(limits);
    reader.decode()
}

/// Check that a frame's encoding is one mcr reads and its buffer matches its size.
pub fn check_frame(frame: &ImageFrame) -> Result<(), FrameError> {
    check(frame).map(|_| ())
}

fn check(frame: &ImageFrame) -> Result<Layout, FrameError> {
    let l = layout(&frame.encoding).ok_or_else(|| FrameError::Encoding(frame.encoding.clone()))?;
    let min_step = frame.width.saturating_mul(l.channels as u32);
    let expected = frame.height as usize * frame.step as usize;
    if frame.step < min_step
        || frame.data.len() != expected
        || frame.width == 0
        || frame.height == 0
    {
        return Err(FrameError::Size {
            encoding: frame.encoding.clone(),
            width: frame.width,
            height: frame.height,
            step: frame.step,
            min_step,
            expected,
            got: frame.data.len(),
        });
    }
    Ok(l)
}

/// Check a frame and return it as packed rgb8 rows.
pub fn to_packed_rgb(frame: &ImageFrame) -> Result<Cow<'_, [u8]>, FrameError> {
    let l = check(frame)?;
    let (w, h) = (frame.width as usize, frame.height as usize);
    let min_step = frame.width * l.channels as u32;
    if l.rgb == [0, 1, 2] && l.channels == 3 && frame.step == min_step {
        return Ok(Cow::Borrowed(&frame.data));
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for row in frame.data.chunks_exact(frame.step as usize) {
        for px in row[..w * l.channels].chunks_exact(l.channels) {
            out.extend(l.rgb.map(|i| px[i]));
        }
    }
    Ok(Cow::Owned(out))
}

/// torchvision's `Resize(256)` output size: the shorter side becomes 256, the longer one
/// `int(256 * long / short)` (truncated, as torchvision does).
fn resized_size(width: u32, height: u32) -> (u32, u32) {
    let (short, long) = (width.min(height), width.max(height));
    let new_long = (u64::from(RESIZE_SHORT) * u64::from(long) / u64::from(short)) as u32;
    if width <= height {
        (RESIZE_SHORT, new_long)
    } else {
        (new_long, RESIZE_SHORT)
    }
}

/// torchvision's `CenterCrop` offset: `int(round((size - crop) / 2))`, with Python's
/// round-half-to-even, which matters on odd differences (341 - 224 = 117 → 58, not 59).
fn crop_offset(size: u32) -> usize {
    (f64::from(size - CROP) / 2.0).round_ties_even() as usize
}

/// The pixel of a `width` × `height` frame that pixel (`x`, `y`) of the encoder's 224² crop comes
/// from (nearest): how masks and overlays line up with what the encoder sees.
pub fn crop_source_pixel(width: u32, height: u32, x: u32, y: u32) -> (u32, u32) {
    let (rw, rh) = resized_size(width, height);
    let (left, top) = (crop_offset(rw) as f64, crop_offset(rh) as f64);
    let back = |c: u32, off: f64, resized: u32, full: u32| {
        (((f64::from(c) + off + 0.5) * f64::from(full) / f64::from(resized)) as u32).min(full - 1)
    };
    (back(x, left, rw, width), back(y, top, rh, height))
}

/// Keeps the resizer and its buffers between frames, so the control loop does not allocate.
pub struct Preprocessor {
    resizer: Resizer,
}

impl Default for Preprocessor {
    fn default() -> Self {
        Preprocessor { resizer: Resizer::new() }
    }
}

impl Preprocessor {
    /// A frame → `3 × 224 × 224` normalised values, channels first.
    pub fn run(&mut self, frame: &ImageFrame) -> Result<Vec<f32>, FrameError> {
        let rgb = to_packed_rgb(frame)?;
        self.run_packed(frame.width, frame.height, &rgb)
    }

    /// Same as [`Preprocessor::run`] for a packed rgb8 buffer (decoded image files).
    pub fn run_packed(
        &mut self,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<Vec<f32>, FrameError> {
        let resized = self.resize_short_side(width, height, rgb)?;
        let mut out = vec![0f32; 3 * (CROP * CROP) as usize];
        for (y, row) in centre_crop_rows(&resized).enumerate() {
            normalise_row(row, y, &mut out);
        }
        Ok(out)
    }

    /// The 224² rgb8 crop [`Preprocessor::run_packed`] normalises: what the encoder sees, for
    /// people to look at.
    pub fn crop_rgb(
        &mut self,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<PackedRgb, FrameError> {
        let resized = self.resize_short_side(width, height, rgb)?;
        Ok(PackedRgb {
            width: CROP,
            height: CROP,
            rgb: centre_crop_rows(&resized).flatten().copied().collect(),
        })
    }

    /// The first half of the runtime's preprocessing: the shorter side resized to 256 (what
    /// pre-training stores, so its random crops come from the frame the runtime crops from).
    pub fn resize_short_side(
        &mut self,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<PackedRgb, FrameError> {
        let size_error = |got| FrameError::Size {
            encoding: "rgb8".into(),
            width,
            height,
            step: width * 3,
            min_step: width * 3,
            expected: (width * height * 3) as usize,
            got,
        };
        let got = rgb.len();
        if width == 0 || height == 0 || got != (width * height * 3) as usize {
            return Err(size_error(got));
        }
        let (rw, rh) = resized_size(width, height);
        let src =
            ImageRef::new(width, height, rgb, PixelType::U8x3).map_err(|_| size_error(got))?;
        let mut dst = Image::new(rw, rh, PixelType::U8x3);
        let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
        self.resizer.resize(&src, &mut dst, &options).map_err(|_| size_error(got))?;
        Ok(PackedRgb { width: rw, height: rh, rgb: dst.into_vec() })
    }

    /// The box `crop` of `frame`, resized to 224² (bilinear, antialiased) and normalised as
    /// [`Preprocessor::run`] does: torchvision's `RandomResizedCrop` for a box drawn elsewhere.
    pub fn crop_resize(
        &mut self,
        frame: &PackedRgb,
        crop: CropBox,
    ) -> Result<Vec<f32>, FrameError> {
        let bad = || FrameError::Size {
            encoding: "rgb8".into(),
            width: frame.width,
            height: frame.height,
            step: frame.width * 3,
            min_step: frame.width * 3,
            expected: (frame.width * frame.height * 3) as usize,
            got: frame.rgb.len(),
        };
        let fits = crop.width > 0
            && crop.height > 0
            && crop.left + crop.width <= frame.width
            && crop.top + crop.height <= frame.height;
        if !fits || frame.rgb.len() != (frame.width * frame.height * 3) as usize {
            return Err(bad());
        }
        let src = ImageRef::new(frame.width, frame.height, &frame.rgb, PixelType::U8x3)
            .map_err(|_| bad())?;
        let mut dst = Image::new(CROP, CROP, PixelType::U8x3);
        let options =
            ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear)).crop(
                f64::from(crop.left),
                f64::from(crop.top),
                f64::from(crop.width),
                f64::from(crop.height),
            );
        self.resizer.resize(&src, &mut dst, &options).map_err(|_| bad())?;
        let mut out = vec![0f32; 3 * (CROP * CROP) as usize];
        for (y, row) in dst.buffer().chunks_exact(CROP as usize * 3).enumerate() {
            normalise_row(row, y, &mut out);
        }
        Ok(out)
    }
}

/// A packed rgb8 image.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedRgb {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// A pixel rectangle of an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropBox {
    pub left: u32,
    pub top: u32,
    pub width: u32,
    pub height: u32,
}

/// The rows of the centre 224² of an image resized by [`Preprocessor::resize_short_side`].
fn centre_crop_rows(resized: &PackedRgb) -> impl Iterator<Item = &[u8]> {
    let (left, top) = (crop_offset(resized.width), crop_offset(resized.height));
    (0..CROP as usize).map(move |y| {
        &resized.rgb[((top + y) * resized.width as usize + left) * 3..][..CROP as usize * 3]
    })
}

/// Row `y` of a 224-wide rgb8 crop into the channels-first, ImageNet-normalised output.
fn normalise_row(row: &[u8], y: usize, out: &mut [f32]) {
    let plane = (CROP * CROP) as usize;
    for (x, px) in row.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + y * CROP as usize + x] = (f32::from(px[c]) / 255.0 - MEAN[c]) / STD[c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_follow_torchvision() {
        assert_eq!(resized_size(640, 480), (341, 256));
        assert_eq!(resized_size(480, 640), (256, 341));
        assert_eq!(resized_size(256, 256), (256, 256));
        assert_eq!(crop_offset(341), 58);
        assert_eq!(crop_offset(256), 16);
        assert_eq!(crop_offset(227), 2); // 1.5 rounds to even
    }

    #[test]
    fn channel_orders_agree() {
        let rgb = ImageFrame::rgb8(2, 1, vec![10, 20, 30, 40, 50, 60]);
        let bgra = ImageFrame {
            width: 2,
            height: 1,
            encoding: "bgra8".into(),
            step: 12,
            data: vec![30, 20, 10, 255, 60, 50, 40, 255, 0, 0, 0, 0][..8].to_vec(),
        };
        // step 12 with 8 bytes of data is a size error, not a silent read.
        assert!(matches!(to_packed_rgb(&bgra), Err(FrameError::Size { .. })));
        let bgra = ImageFrame { step: 8, ..bgra };
        assert_eq!(to_packed_rgb(&bgra), to_packed_rgb(&rgb));
        let padded = ImageFrame {
            width: 2,
            height: 1,
            encoding: "bgr8".into(),
            step: 8,
            data: vec![30, 20, 10, 60, 50, 40, 0, 0],
        };
        assert_eq!(*to_packed_rgb(&padded).expect("valid"), rgb.data);
    }

    #[test]
    fn bad_frames_name_what_is_wrong() {
        let mono = ImageFrame {
            width: 4,
            height: 4,
            encoding: "mono8".into(),
            step: 4,
            data: vec![0; 16],
        };
        let e = to_packed_rgb(&mono).expect_err("mono8 is refused");
        assert!(e.to_string().contains("mono8"));
        let short = ImageFrame::rgb8(640, 480, vec![0; 640 * 479 * 3]);
        let e = Preprocessor::default().run(&short).expect_err("short buffer is refused");
        assert!(e.to_string().contains("921600"), "{e}");
        // Small frames are upscaled, as torchvision's Resize does.
        let tiny = ImageFrame::rgb8(100, 80, vec![0; 100 * 80 * 3]);
        assert_eq!(Preprocessor::default().run(&tiny).map(|v| v.len()), Ok(3 * 224 * 224));
    }

    #[test]
    fn the_centre_crop_box_is_the_runtime_crop() {
        let rgb: Vec<u8> = (0..640 * 480 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut pre = Preprocessor::default();
        let runtime = pre.run_packed(640, 480, &rgb).expect("valid");
        let resized = pre.resize_short_side(640, 480, &rgb).expect("valid");
        assert_eq!((resized.width, resized.height), (341, 256));
        let centre = CropBox { left: 58, top: 16, width: 224, height: 224 };
        assert_eq!(pre.crop_resize(&resized, centre).expect("inside"), runtime);
        let outside = CropBox { left: 200, top: 0, width: 224, height: 224 };
        assert!(
            pre.crop_resize(&resized, outside).is_err(),
            "a box past the right edge is refused"
        );
    }

    #[test]
    fn a_flat_frame_normalises_to_imagenet_values() {
        let grey = ImageFrame::rgb8(640, 480, vec![128; 640 * 480 * 3]);
        let out = Preprocessor::default().run(&grey).expect("valid");
        assert_eq!(out.len(), 3 * 224 * 224);
        for c in 0..3 {
            let want = (128.0 / 255.0 - MEAN[c]) / STD[c];
            assert!((out[c * 224 * 224 + 1000] - want).abs() < 1e-5);
        }
    }
}
