//! Camera frame → encoder input, exactly as the encoder's authors preprocess it (its family's
//! [`Recipe`]): for MCR and R3M, resize the shorter side to 256 (bilinear, antialiased like
//! PIL) and centre-crop 224; VC-1 the same with PIL's bicubic; MVP the lower-centre square
//! resized as OpenCV's `INTER_LINEAR`; HRP the whole frame squashed to the square, bilinear
//! without antialiasing. Then scale to [0, 1], ImageNet normalise, channels first.
//!
//! Checks the frame before touching it: an unknown encoding or a buffer that does not match
//! `height × step` is an error naming both. Pure CPU code; no libtorch.

use std::borrow::Cow;

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

use crate::spaces::ImageFrame;
use crate::weights::Recipe;

/// Side of the square a ResNet encoder sees (a ViT's may differ: [`Preprocessor::side`]).
pub const CROP: u32 = 224;
/// MVP's lower-centre square is 448 of a 480-row frame (`mvp/bc/dataset.py::resize_crop`).
const LOWER_SQUARE: (u32, u32) = (448, 480);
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

/// MVP's lower-centre square of a `width` × `height` frame: 448 rows of 480 (scaled for other
/// heights, at most the width), touching the bottom, `ceil((width - side) / 2)` from the left.
fn lower_centre_square(width: u32, height: u32) -> CropBox {
    let (num, den) = LOWER_SQUARE;
    let side = ((u64::from(height) * u64::from(num) + u64::from(den) / 2) / u64::from(den))
        .clamp(1, u64::from(width.min(height))) as u32;
    CropBox { left: (width - side).div_ceil(2), top: height - side, width: side, height: side }
}

/// The box `crop` of a packed rgb8 image resized to `side`² by bilinear interpolation without
/// antialiasing, in float (OpenCV's `INTER_LINEAR` on a float image, torch's `interpolate(…,
/// "bilinear", align_corners=False)`): source positions at pixel centres, clamped at the edges.
/// Values stay in 0–255, unrounded, packed.
fn bilinear(rgb: &[u8], width: u32, crop: CropBox, side: u32) -> Vec<f32> {
    let taps = |out: u32, len: u32, start: u32| -> Vec<(usize, usize, f32)> {
        let scale = f64::from(len) / f64::from(out);
        (0..out)
            .map(|o| {
                let s = ((f64::from(o) + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as u32).min(len - 1);
                let i1 = (i0 + 1).min(len - 1);
                ((start + i0) as usize, (start + i1) as usize, (s - f64::from(i0)) as f32)
            })
            .collect()
    };
    let (xs, ys) = (taps(side, crop.width, crop.left), taps(side, crop.height, crop.top));
    let px = |x: usize, y: usize, c: usize| f32::from(rgb[(y * width as usize + x) * 3 + c]);
    let mut out = Vec::with_capacity((side * side * 3) as usize);
    for &(y0, y1, fy) in &ys {
        for &(x0, x1, fx) in &xs {
            for c in 0..3 {
                let top = px(x0, y0, c) * (1.0 - fx) + px(x1, y0, c) * fx;
                let bottom = px(x0, y1, c) * (1.0 - fx) + px(x1, y1, c) * fx;
                out.push(top * (1.0 - fy) + bottom * fy);
            }
        }
    }
    out
}

/// The pixel of a `width` × `height` frame that pixel (`x`, `y`) of MCR's 224² crop comes from
/// (nearest).
fn crop_source_pixel(width: u32, height: u32, x: u32, y: u32) -> (u32, u32) {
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
    recipe: Recipe,
    side: u32,
}

impl Default for Preprocessor {
    /// MCR's: what the ResNet encoders (MCR, R3M, mcr's own) are preprocessed with.
    fn default() -> Self {
        Preprocessor::new(Recipe::ShortSide256Crop, CROP)
    }
}

/// The encoder's square input before normalisation: rgb8 where the recipe ends in an 8-bit
/// image (PIL's), float 0–255 where its authors interpolate in float.
enum Square {
    Bytes(Vec<u8>),
    Floats(Vec<f32>),
}

impl Preprocessor {
    /// The recipe at `side` pixels. The centre-crop recipes (ResNets, VC-1) always crop 224 (an
    /// encoder that wants another side then refuses the input, naming both); the lower-centre
    /// and squash recipes take any side.
    pub fn new(recipe: Recipe, side: u32) -> Preprocessor {
        let side = match recipe {
            Recipe::ShortSide256Crop | Recipe::ShortSide256BicubicCrop => CROP,
            Recipe::LowerCentreSquare | Recipe::Squash | Recipe::ShortSide256CropResized => {
                side.max(1)
            }
        };
        Preprocessor { resizer: Resizer::new(), recipe, side }
    }

    /// What an encoder of `family` and `backbone` is fed: the family's recipe at the backbone's
    /// input side.
    pub fn for_encoder(family: crate::weights::Family, backbone: crate::weights::Backbone) -> Self {
        Preprocessor::new(family.recipe(), backbone.input_size() as u32)
    }

    /// Side of the square it produces.
    pub fn side(&self) -> u32 {
        self.side
    }

    /// The recipe it follows.
    pub fn recipe(&self) -> Recipe {
        self.recipe
    }

    /// The pixel of a `width` × `height` frame that pixel (`x`, `y`) of a 224² map over what
    /// this recipe shows the encoder comes from (nearest): how masks and overlays line up with
    /// it. The centre-crop recipes' map is over the 224² crop (learning from scratch shrinks that
    /// same crop), the lower-centre recipe's over its square, the squash's over the whole frame.
    pub fn source_pixel(&self, width: u32, height: u32, x: u32, y: u32) -> (u32, u32) {
        let in_box = |b: CropBox| {
            let back = |c: u32, start: u32, len: u32, full: u32| {
                (start + ((f64::from(c) + 0.5) * f64::from(len) / f64::from(CROP)) as u32)
                    .min(full - 1)
            };
            (back(x, b.left, b.width, width), back(y, b.top, b.height, height))
        };
        match self.recipe {
            Recipe::ShortSide256Crop
            | Recipe::ShortSide256BicubicCrop
            | Recipe::ShortSide256CropResized => crop_source_pixel(width, height, x, y),
            Recipe::LowerCentreSquare => in_box(lower_centre_square(width, height)),
            Recipe::Squash => in_box(CropBox { left: 0, top: 0, width, height }),
        }
    }

    /// The preprocessing's identity, carried with features computed on another host: a head may
    /// use features only if they were preprocessed as its training frames were.
    pub fn version(&self) -> String {
        match self.side {
            CROP => self.recipe.to_string(),
            side => format!("{}@{side}", self.recipe),
        }
    }

    /// A frame → `3 × side × side` normalised values, channels first.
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
        let side = self.side as usize;
        let mut out = vec![0f32; 3 * side * side];
        match self.square(width, height, rgb)? {
            Square::Bytes(px) => {
                for (y, row) in px.chunks_exact(side * 3).enumerate() {
                    normalise_row(row.iter().map(|&v| f32::from(v)), y, side, &mut out);
                }
            }
            Square::Floats(px) => {
                for (y, row) in px.chunks_exact(side * 3).enumerate() {
                    normalise_row(row.iter().copied(), y, side, &mut out);
                }
            }
        }
        Ok(out)
    }

    /// The rgb8 square [`Preprocessor::run_packed`] normalises (rounded where the recipe is in
    /// float): what the encoder sees, for people to look at.
    pub fn crop_rgb(
        &mut self,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<PackedRgb, FrameError> {
        let rgb = match self.square(width, height, rgb)? {
            Square::Bytes(px) => px,
            Square::Floats(px) => px.iter().map(|v| v.round().clamp(0.0, 255.0) as u8).collect(),
        };
        Ok(PackedRgb { width: self.side, height: self.side, rgb })
    }

    fn square(&mut self, width: u32, height: u32, rgb: &[u8]) -> Result<Square, FrameError> {
        let full = CropBox { left: 0, top: 0, width, height };
        Ok(match self.recipe {
            Recipe::ShortSide256Crop => {
                let resized = self.resize_short_side_256(width, height, rgb)?;
                Square::Bytes(centre_crop_rows(&resized).flatten().copied().collect())
            }
            Recipe::ShortSide256BicubicCrop => {
                check_packed(width, height, rgb)?;
                let (rw, rh) = resized_size(width, height);
                let resized = PackedRgb {
                    width: rw,
                    height: rh,
                    rgb: pil_resize(rgb, (width, height), (rw, rh), PilFilter::Bicubic),
                };
                Square::Bytes(centre_crop_rows(&resized).flatten().copied().collect())
            }
            Recipe::LowerCentreSquare => {
                check_packed(width, height, rgb)?;
                Square::Floats(bilinear(rgb, width, lower_centre_square(width, height), self.side))
            }
            Recipe::Squash => {
                check_packed(width, height, rgb)?;
                Square::Floats(bilinear(rgb, width, full, self.side))
            }
            Recipe::ShortSide256CropResized => {
                let resized = self.resize_short_side_256(width, height, rgb)?;
                let centre: Vec<u8> = centre_crop_rows(&resized).flatten().copied().collect();
                let (crop, side) = ((CROP, CROP), (self.side, self.side));
                Square::Bytes(pil_resize(&centre, crop, side, PilFilter::Bilinear))
            }
        })
    }

    /// The first half of the runtime's preprocessing: the shorter side resized to 256 (what
    /// pre-training stores, so its random crops come from the frame the runtime crops from).
    pub fn resize_short_side_256(
        &mut self,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<PackedRgb, FrameError> {
        check_packed(width, height, rgb)?;
        let size_error = || packed_size_error(width, height, rgb.len());
        let (rw, rh) = resized_size(width, height);
        let src = ImageRef::new(width, height, rgb, PixelType::U8x3).map_err(|_| size_error())?;
        let mut dst = Image::new(rw, rh, PixelType::U8x3);
        let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
        self.resizer.resize(&src, &mut dst, &options).map_err(|_| size_error())?;
        Ok(PackedRgb { width: rw, height: rh, rgb: dst.into_vec() })
    }

    /// The box `crop` of `frame`, resized to 224² (bilinear, antialiased) and normalised as
    /// [`Preprocessor::run`] does: torchvision's `RandomResizedCrop` for a box drawn elsewhere.
    pub fn crop_resize(
        &mut self,
        frame: &PackedRgb,
        crop: CropBox,
    ) -> Result<Vec<f32>, FrameError> {
        let bad = || packed_size_error(frame.width, frame.height, frame.rgb.len());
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
        let px = dst.buffer();
        let mut out = vec![0f32; 3 * (CROP * CROP) as usize];
        for (y, row) in px.chunks_exact(CROP as usize * 3).enumerate() {
            normalise_row(row.iter().map(|&v| f32::from(v)), y, CROP as usize, &mut out);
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

/// Row `y` of a `side`-wide packed rgb square (values 0–255) into the channels-first,
/// ImageNet-normalised output.
fn normalise_row(row: impl Iterator<Item = f32>, y: usize, side: usize, out: &mut [f32]) {
    let plane = side * side;
    for (i, v) in row.enumerate() {
        let (x, c) = (i / 3, i % 3);
        out[c * plane + y * side + x] = (v / 255.0 - MEAN[c]) / STD[c];
    }
}

/// [`Preprocessor::run`]'s normalisation on a batch of rgb8 squares `[N, 3, side, side]` (u8, as
/// [`Preprocessor::crop_rgb`] makes them, channels first), in libtorch: for the encoder trained
/// from scratch, whose frames are kept as bytes (a quarter of the memory) and normalised per batch.
pub(crate) fn normalise_rgb8(squares: &tch::Tensor) -> tch::Tensor {
    let opts = (tch::Kind::Float, squares.device());
    let mean = tch::Tensor::from_slice(&MEAN).to_device(opts.1).view([1, 3, 1, 1]);
    let std = tch::Tensor::from_slice(&STD).to_device(opts.1).view([1, 3, 1, 1]);
    (squares.to_kind(opts.0) / 255.0 - mean) / std
}

/// PIL's two filters mcr's recipes use, as `libImaging/Resample.c` defines them.
#[derive(Clone, Copy)]
enum PilFilter {
    /// a = −0.5, support 2.
    Bicubic,
    /// The triangle, support 1.
    Bilinear,
}

impl PilFilter {
    fn support(self) -> f64 {
        match self {
            PilFilter::Bicubic => 2.0,
            PilFilter::Bilinear => 1.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            PilFilter::Bicubic => {
                let a = -0.5;
                if x < 1.0 {
                    ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * a
                } else {
                    0.0
                }
            }
            PilFilter::Bilinear => (1.0 - x).max(0.0),
        }
    }
}

/// PIL's `Image.resize(…, filter)` of a packed rgb8 image, to the bit: its kernel (widened by
/// the scale when shrinking), its 22-bit fixed-point weights, and its two passes, horizontal
/// first, each rounded and clipped to 8 bits (`libImaging/Resample.c`). A bicubic kernel
/// overshoots at hard edges, so where the intermediate is clipped decides pixels by several
/// levels; no general-purpose resizer clips where PIL does, nor rounds where it does.
fn pil_resize(
    rgb: &[u8],
    (width, height): (u32, u32),
    (out_w, out_h): (u32, u32),
    filter: PilFilter,
) -> Vec<u8> {
    const BITS: u32 = 22;
    // For each output position: the first input index and its fixed-point weights.
    let taps = |input: u32, output: u32| -> Vec<(usize, Vec<i64>)> {
        let scale = f64::from(input) / f64::from(output);
        let filter_scale = scale.max(1.0);
        let support = filter.support() * filter_scale;
        (0..output)
            .map(|o| {
                let centre = (f64::from(o) + 0.5) * scale;
                let first = ((centre - support + 0.5) as i64).max(0);
                let last = ((centre + support + 0.5) as i64).min(i64::from(input));
                let w: Vec<f64> = (first..last)
                    .map(|i| filter.weight((i as f64 - centre + 0.5) / filter_scale))
                    .collect();
                let total: f64 = w.iter().sum();
                let fixed = w
                    .iter()
                    .map(|&w| {
                        let w = if total != 0.0 { w / total } else { w };
                        let v = w * f64::from(1u32 << BITS);
                        (if v >= 0.0 { v + 0.5 } else { v - 0.5 }) as i64
                    })
                    .collect();
                (first as usize, fixed)
            })
            .collect()
    };
    let clip = |acc: i64| (acc >> BITS).clamp(0, 255) as u8;
    let round = 1i64 << (BITS - 1);
    let (w, h, ow, oh) = (width as usize, height as usize, out_w as usize, out_h as usize);
    let across = taps(width, out_w);
    let mut wide = vec![0u8; ow * h * 3];
    for y in 0..h {
        let row = &rgb[y * w * 3..][..w * 3];
        for (x, (first, k)) in across.iter().enumerate() {
            for c in 0..3 {
                let acc = k
                    .iter()
                    .enumerate()
                    .fold(round, |acc, (i, &k)| acc + i64::from(row[(first + i) * 3 + c]) * k);
                wide[(y * ow + x) * 3 + c] = clip(acc);
            }
        }
    }
    let down = taps(height, out_h);
    let mut out = vec![0u8; ow * oh * 3];
    for (y, (first, k)) in down.iter().enumerate() {
        for x in 0..ow * 3 {
            let acc = k
                .iter()
                .enumerate()
                .fold(round, |acc, (i, &k)| acc + i64::from(wide[(first + i) * ow * 3 + x]) * k);
            out[y * ow * 3 + x] = clip(acc);
        }
    }
    out
}

/// A packed rgb8 buffer of `width` × `height`, or the size error naming what it holds.
fn check_packed(width: u32, height: u32, rgb: &[u8]) -> Result<(), FrameError> {
    if width == 0 || height == 0 || rgb.len() != (width * height * 3) as usize {
        return Err(packed_size_error(width, height, rgb.len()));
    }
    Ok(())
}

/// The size error of a packed rgb8 buffer of `got` bytes that should be `width` × `height`.
fn packed_size_error(width: u32, height: u32, got: usize) -> FrameError {
    FrameError::Size {
        encoding: "rgb8".into(),
        width,
        height,
        step: width * 3,
        min_step: width * 3,
        expected: (width * height * 3) as usize,
        got,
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
        let resized = pre.resize_short_side_256(640, 480, &rgb).expect("valid");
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
    fn mvp_s_square_is_the_lower_centre_448_of_a_realsense_frame() {
        assert_eq!(
            lower_centre_square(640, 480),
            CropBox { left: 96, top: 32, width: 448, height: 448 }
        );
        // A portrait frame keeps the square inside its width.
        assert_eq!(lower_centre_square(300, 480).width, 300);
        // Halving a ramp by bilinear interpolation at pixel centres averages each pair.
        let ramp: Vec<u8> = (0..4u8).flat_map(|v| [v * 10; 3]).collect();
        let row = CropBox { left: 0, top: 0, width: 4, height: 1 };
        let out = bilinear(&ramp, 4, row, 2);
        assert_eq!(out.len(), 2 * 2 * 3);
        assert_eq!((out[0], out[3]), (5.0, 25.0));
    }

    #[test]
    fn every_recipe_gives_its_side_and_says_which_it_is() {
        let rgb: Vec<u8> = (0..640 * 480 * 3).map(|i| (i * 7 % 251) as u8).collect();
        for recipe in [
            Recipe::ShortSide256Crop,
            Recipe::ShortSide256BicubicCrop,
            Recipe::LowerCentreSquare,
            Recipe::Squash,
            Recipe::ShortSide256CropResized,
        ] {
            let side = match recipe {
                Recipe::Squash => 256,
                Recipe::ShortSide256CropResized => 84,
                _ => 224,
            };
            let mut pre = Preprocessor::new(recipe, side);
            let out = pre.run_packed(640, 480, &rgb).expect("valid");
            assert_eq!(out.len(), (3 * side * side) as usize, "{recipe}");
            assert!(pre.version().starts_with(&recipe.to_string()));
            assert_eq!(pre.crop_rgb(640, 480, &rgb).expect("valid").rgb.len(), out.len());
            let short = pre.run_packed(640, 480, &rgb[1..]).expect_err("short buffer");
            assert!(short.to_string().contains("921600"), "{short}");
        }
        assert_eq!(Preprocessor::default().version(), "short256-crop224-imagenet/1");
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
