//! Loss curves as a PNG drawn straight into pixels (no plotting stack needed), with faint
//! horizontal grid lines at integer values: the training report's train (blue) and validation
//! (orange) NLL per epoch, and pre-training's three terms per step (blue tcl, orange dyn, green
//! act).

use std::path::Path;

use image::{Rgb, RgbImage};

const W: u32 = 800;
const H: u32 = 400;
const MARGIN: u32 = 30;

const PALETTE: [Rgb<u8>; 4] =
    [Rgb([31, 119, 180]), Rgb([255, 127, 14]), Rgb([44, 160, 44]), Rgb([214, 39, 40])];

/// Why a plot was not written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{path}: no finite losses to plot")]
    NothingFinite { path: std::path::PathBuf },
    #[error("writing the plot {path}: {cause}")]
    Write { path: std::path::PathBuf, cause: image::ImageError },
}

pub fn loss_curves(path: &Path, train: &[f64], val: &[f64]) -> Result<(), PlotError> {
    curves(path, &[train, val])
}

/// Each series in the next palette colour, over a shared x axis (its index).
pub fn curves(path: &Path, series: &[&[f64]]) -> Result<(), PlotError> {
    let mut img = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let finite = series.iter().flat_map(|s| s.iter()).copied().filter(|v| v.is_finite());
    let (lo, hi) =
        finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !(lo.is_finite() && hi.is_finite()) || series.first().is_none_or(|s| s.is_empty()) {
        return Err(PlotError::NothingFinite { path: path.to_owned() });
    }
    let span = (hi - lo).max(1e-6);
    let n = series.iter().map(|s| s.len()).max().unwrap_or(0).max(2);
    let x = |i: usize| MARGIN as f64 + i as f64 / (n - 1) as f64 * f64::from(W - 2 * MARGIN);
    let y = |v: f64| f64::from(H - MARGIN) - (v - lo) / span * f64::from(H - 2 * MARGIN);
    for level in (lo.ceil() as i64)..=(hi.floor() as i64) {
        let yy = y(level as f64).round() as u32;
        for xx in MARGIN..W - MARGIN {
            img.put_pixel(xx, yy.min(H - 1), Rgb([225, 225, 225]));
        }
    }
    for xx in MARGIN..W - MARGIN {
        img.put_pixel(xx, H - MARGIN, Rgb([0, 0, 0]));
    }
    for yy in MARGIN..=H - MARGIN {
        img.put_pixel(MARGIN, yy, Rgb([0, 0, 0]));
    }
    for (values, colour) in series.iter().zip(PALETTE.iter().cycle()) {
        let colour = *colour;
        for (i, w) in values.windows(2).enumerate() {
            if w[0].is_finite() && w[1].is_finite() {
                line(&mut img, (x(i), y(w[0])), (x(i + 1), y(w[1])), colour);
            }
        }
    }
    img.save(path).map_err(|cause| PlotError::Write { path: path.to_owned(), cause })
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        let (px, py) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        for (dx, dy) in [(0, 0), (0, 1), (1, 0)] {
            let (xx, yy) = (px.round() as i64 + dx, py.round() as i64 + dy);
            if xx >= 0 && yy >= 0 && (xx as u32) < img.width() && (yy as u32) < img.height() {
                img.put_pixel(xx as u32, yy as u32, c);
            }
        }
    }
}
