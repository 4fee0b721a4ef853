//! Normal-prediction metrics on foreground pixels (DSINE / Marigold definitions,
//! docs/metrics.md §2.4).
//!
//! Inputs are normal maps stored as images, n encoded as (n + 1)/2 per channel. Per pixel the
//! angular error is acos(clamp(n̂_pred · n̂_gt, −1, 1)) in degrees (both unit-normalised; a zero
//! predicted vector counts as 90°). Foreground: the mask image when given (first channel > 0.5),
//! else the GT alpha channel when present (> 0.5), else every pixel whose decoded GT vector has
//! length in [0.5, 1.5] (this drops white, black and mid-grey backgrounds).
//!
//! Two poolings, both reported: `pooled` concatenates the errors of all pixels of all images
//! (DSINE); `per_image` computes each metric per image and averages over images (Marigold).
//! The median of an even count is the mean of the two middle values (numpy).

use crate::io::image::Image;
use crate::{Error, Result};

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NormalStats {
    pub mean: f64,
    pub median: f64,
    pub rmse: f64,
    /// Percentages of pixels with error below 11.25°, 22.5° and 30°.
    pub within_11_25: f64,
    pub within_22_5: f64,
    pub within_30: f64,
    pub pixels: usize,
}

#[derive(Clone, Debug)]
pub struct NormalReport {
    pub pooled: NormalStats,
    pub per_image: NormalStats,
    pub images: usize,
    /// Per-image stats, in input order.
    pub each: Vec<NormalStats>,
}

fn decode(img: &Image, x: usize, y: usize) -> [f64; 3] {
    [0, 1, 2].map(|c| 2.0 * img.at(x, y, c.min(img.channels - 1)) as f64 - 1.0)
}

/// Angular errors (degrees) of the foreground pixels of one image pair.
pub fn angular_errors(pred: &Image, gt: &Image, mask: Option<&Image>) -> Result<Vec<f64>> {
    let op = "eval::normals";
    if (pred.width, pred.height) != (gt.width, gt.height) {
        return Err(Error::invalid(
            op,
            format!("prediction is {}x{}, GT is {}x{}", pred.width, pred.height, gt.width, gt.height),
        ));
    }
    if pred.channels < 3 || gt.channels < 3 {
        return Err(Error::invalid(op, "normal maps need 3 channels".to_string()));
    }
    if let Some(m) = mask {
        if (m.width, m.height) != (gt.width, gt.height) {
            return Err(Error::invalid(
                op,
                format!("mask is {}x{}, GT is {}x{}", m.width, m.height, gt.width, gt.height),
            ));
        }
    }
    let mut errs = Vec::new();
    for y in 0..gt.height {
        for x in 0..gt.width {
            let g = decode(gt, x, y);
            let gl = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            let fg = match mask {
                Some(m) => m.at(x, y, 0) > 0.5,
                None if gt.channels == 4 => gt.at(x, y, 3) > 0.5,
                None => (0.5..=1.5).contains(&gl),
            };
            if !fg || gl == 0.0 {
                continue;
            }
            let p = decode(pred, x, y);
            let pl = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let e = if pl == 0.0 {
                90.0
            } else {
                let c = (p[0] * g[0] + p[1] * g[1] + p[2] * g[2]) / (pl * gl);
                c.clamp(-1.0, 1.0).acos().to_degrees()
            };
            errs.push(e);
        }
    }
    Ok(errs)
}

/// Statistics of a list of errors (degrees). Empty input gives NaNs.
pub fn stats(errs: &[f64]) -> NormalStats {
    let n = errs.len();
    if n == 0 {
        return NormalStats {
            mean: f64::NAN,
            median: f64::NAN,
            rmse: f64::NAN,
            within_11_25: f64::NAN,
            within_22_5: f64::NAN,
            within_30: f64::NAN,
            pixels: 0,
        };
    }
    let mut s = errs.to_vec();
    s.sort_by(f64::total_cmp);
    let median = if n % 2 == 1 { s[n / 2] } else { 0.5 * (s[n / 2 - 1] + s[n / 2]) };
    let pct = |t: f64| 100.0 * errs.iter().filter(|&&e| e < t).count() as f64 / n as f64;
    NormalStats {
        mean: errs.iter().sum::<f64>() / n as f64,
        median,
        rmse: (errs.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt(),
        within_11_25: pct(11.25),
        within_22_5: pct(22.5),
        within_30: pct(30.0),
        pixels: n,
    }
}

/// Both poolings over a set of image pairs. Images without foreground pixels are skipped by the
/// per-image average (and counted in neither).
pub fn evaluate(pairs: &[(Image, Image, Option<Image>)]) -> Result<NormalReport> {
    let mut all = Vec::new();
    let mut each = Vec::new();
    for (p, g, m) in pairs {
        let e = angular_errors(p, g, m.as_ref())?;
        each.push(stats(&e));
        all.extend(e);
    }
    let valid: Vec<&NormalStats> = each.iter().filter(|s| s.pixels > 0).collect();
    let k = valid.len() as f64;
    let avg = |f: fn(&NormalStats) -> f64| {
        if valid.is_empty() {
            f64::NAN
        } else {
            valid.iter().map(|s| f(s)).sum::<f64>() / k
        }
    };
    let per_image = NormalStats {
        mean: avg(|s| s.mean),
        median: avg(|s| s.median),
        rmse: avg(|s| s.rmse),
        within_11_25: avg(|s| s.within_11_25),
        within_22_5: avg(|s| s.within_22_5),
        within_30: avg(|s| s.within_30),
        pixels: all.len(),
    };
    Ok(NormalReport { pooled: stats(&all), per_image, images: pairs.len(), each })
}
