//! The markers' colour, learned from the recording, one model per camera.
//!
//! Fixed thresholds fail on rigs they were not set on: hand-painted markers differ in hue and
//! saturation, two cameras differ in gain and white balance, and a threshold loose enough for
//! the dimmest marker lets the background in. So each camera's segmentation is derived from a
//! sample of its own frames:
//!
//! 1. **White balance** from the background: the per-channel medians of the sample (the markers
//!    are a fraction of a percent of the pixels) give gains that make the background grey, so
//!    hue and chroma below are those of gain-normalised RGB and a colour cast moves neither.
//! 2. **Marker hue**: given (a named `marker_colour`), or, for `auto`, the peaks of the
//!    chroma-weighted hue histogram of the strongly coloured pixels, each tried in step 3; the
//!    hue whose blobs chain into complete marker chains in the most frames wins.
//! 3. **Bootstrap**: a permissive segmentation at that hue, with its chroma floor set just above
//!    the background's chroma (its 99th percentile, markers being too few to move it), chained
//!    base to tip ([`crate::chain::find_ends`]): only blobs on a chain are taken as markers, so
//!    a red cable or a speck of noise does not enter the fit.
//! 4. **Fit**: the markers' hue (circular mean, tolerance from the spread of their core pixels
//!    plus the hue noise expected at the chroma floor), their peak chroma, saturation and value
//!    (low quantiles), and the hue-gated chroma of the background away from every blob. The
//!    chroma floor and seed are set between the two distributions (a likelihood-ratio cut in
//!    one dimension: as low as the dimmest marker needs, never below the background's tail).
//!    Steps 3-4 run twice, the second time segmenting with the first fit, so markers that only
//!    the learned model finds enter the statistics.
//!
//! The result overrides the colour parameters of [`Params`] for that camera and carries the
//! statistics it was fitted from, which go into the Parquet metadata and the summary.

use crate::chain::find_ends;
use crate::imageio::RgbImage;
use crate::numerics::{median, quantile};
use crate::params::Params;
use crate::segment::{segment_with, Classifier};

/// What a camera's model was fitted from (for the metadata and the summary).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColourStats {
    /// Sampled frames whose blobs chained into a marker chain.
    pub frames_used: usize,
    /// Marker blobs the fit used.
    pub markers_used: usize,
    /// Markers' peak chroma (gain-normalised, 0..255): 2nd percentile and median.
    pub peak_chroma_p02: f64,
    pub peak_chroma_median: f64,
    /// Saturation of the markers' core pixels, 2nd percentile.
    pub saturation_p02: f64,
    /// Value of the markers' core pixels, 2nd percentile (0..255).
    pub value_p02: f64,
    /// Background chroma inside the marker hue window, 99.9th percentile.
    pub background_chroma_p999: f64,
    /// Estimated sensor noise, DN (from the background's chroma).
    pub noise_dn: f64,
    /// 99.5th percentile of the core pixels' hue distance from the centre, OpenCV units.
    pub hue_spread_p995: f64,
    /// Chroma between neighbouring markers, 90th percentile (the floor stays above it).
    pub saddle_chroma_p90: f64,
}

/// One camera's colour model: white balance and the segmentation thresholds derived from it.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraColour {
    /// RGB gains applied to every pixel before the test.
    pub gains: [f64; 3],
    pub hue_centre: f64,
    pub hue_tol: f64,
    pub sat_min: f64,
    pub val_min: f64,
    pub chroma_min: f64,
    pub seed_chroma: f64,
    pub edge_chroma: f64,
    /// Median area (px) of the blobs the fit chained: the marker size where an image cannot
    /// measure its own (`Params::marker_area_fallback_px`); 0 = not learned.
    pub marker_area_px: f64,
    pub stats: ColourStats,
}

impl CameraColour {
    /// The fixed thresholds of `p` (at `hue` when given), no white balance; `frames_used` 0
    /// marks it as not learned.
    pub fn fixed(p: &Params, hue: Option<f64>) -> Self {
        Self {
            gains: [1.0; 3],
            hue_centre: hue.unwrap_or(p.hue_centre),
            hue_tol: p.hue_tol,
            sat_min: p.sat_min,
            val_min: p.val_min,
            chroma_min: p.chroma_min,
            seed_chroma: p.seed_chroma,
            edge_chroma: p.edge_chroma,
            marker_area_px: 0.0,
            stats: ColourStats::default(),
        }
    }

    /// `p` with this camera's colour thresholds.
    pub fn apply(&self, p: &Params) -> Params {
        let mut q = p.clone();
        q.hue_centre = self.hue_centre.rem_euclid(180.0);
        q.hue_tol = self.hue_tol;
        q.sat_min = self.sat_min;
        q.val_min = self.val_min;
        q.chroma_min = self.chroma_min;
        q.seed_chroma = self.seed_chroma.max(self.chroma_min);
        q.edge_chroma = self.edge_chroma;
        // a size the user gave wins over the learned one
        if q.marker_area_fallback_px <= 0.0 {
            q.marker_area_fallback_px = self.marker_area_px;
        }
        q
    }
}

/// Both cameras' models.
#[derive(Clone, Debug, PartialEq)]
pub struct ColourModel {
    pub left: CameraColour,
    pub right: CameraColour,
}

impl ColourModel {
    /// Parameters and gains for camera 0 (left) or 1 (right).
    pub fn for_camera(&self, cam: usize, p: &Params) -> (Params, [f64; 3]) {
        let c = if cam == 0 { &self.left } else { &self.right };
        (c.apply(p), c.gains)
    }
}

/// Per-channel gains that make the sample's median pixel grey (same mean level), clamped to
/// [0.5, 2]. Every other pixel of every other row is enough for a median.
pub fn white_balance(images: &[&RgbImage]) -> [f64; 3] {
    let mut hist = [[0u64; 256]; 3];
    for img in images {
        for y in (0..img.height).step_by(2) {
            let row = &img.data[y * img.width * 3..(y + 1) * img.width * 3];
            for px in row.chunks_exact(6) {
                for c in 0..3 {
                    hist[c][px[c] as usize] += 1;
                }
            }
        }
    }
    let med = hist.map(|h| {
        let total: u64 = h.iter().sum();
        let mut acc = 0u64;
        for (v, &n) in h.iter().enumerate() {
            acc += n;
            if 2 * acc >= total {
                return v as f64 + 0.5;
            }
        }
        128.0
    });
    let mean = (med[0] + med[1] + med[2]) / 3.0;
    med.map(|m| (mean / m.max(1.0)).clamp(0.5, 2.0))
}

fn hue_dist(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(180.0);
    d.min(180.0 - d)
}

/// Chroma histogram (0..255) of pixels, `hue_window` restricting it to hues within that
/// distance of `hue` (None: all hues), skipping pixels where `skip` is true; every `stride`-th
/// pixel of every `stride`-th row.
fn chroma_hist(
    img: &RgbImage,
    cl: &Classifier,
    hue_window: Option<(f64, f64)>,
    skip: Option<&[bool]>,
    stride: usize,
    hist: &mut [u64; 256],
) {
    for y in (0..img.height).step_by(stride) {
        for x in (0..img.width).step_by(stride) {
            if skip.is_some_and(|s| s[y * img.width + x]) {
                continue;
            }
            let (r, g, b) = cl.px(&img.data, (y * img.width + x) * 3);
            let (h, c) = Classifier::hue_chroma(r, g, b);
            let keep = match hue_window {
                None => true,
                Some((hc, tol)) => c > 0 && hue_dist(h as f64, hc) <= tol,
            };
            hist[if keep { c as usize } else { 0 }] += 1;
        }
    }
}

fn hist_quantile(hist: &[u64; 256], q: f64) -> f64 {
    let total: u64 = hist.iter().sum();
    if total == 0 {
        return 0.0;
    }
    let target = (q * total as f64).ceil() as u64;
    let mut acc = 0u64;
    for (v, &n) in hist.iter().enumerate() {
        acc += n;
        if acc >= target {
            return v as f64;
        }
    }
    255.0
}

/// Candidate marker hues for `auto`: peaks of the chroma-weighted hue histogram (2-unit bins,
/// circularly smoothed) of pixels whose chroma is well above the background's.
fn hue_candidates(images: &[&RgbImage], cl: &Classifier, chroma_hi: f64, max: usize) -> Vec<f64> {
    let mut hist = [0f64; 90];
    for img in images {
        for y in 0..img.height {
            for x in 0..img.width {
                let (r, g, b) = cl.px(&img.data, (y * img.width + x) * 3);
                let (h, c) = Classifier::hue_chroma(r, g, b);
                if c as f64 >= chroma_hi {
                    hist[((h / 2.0) as usize).min(89)] += c as f64;
                }
            }
        }
    }
    let sm: Vec<f64> = (0..90)
        .map(|i| (0..7).map(|j| hist[(i + 90 + j - 3) % 90]).sum())
        .collect();
    let mut peaks: Vec<(f64, usize)> = (0..90)
        .filter(|&i| sm[i] > 0.0 && sm[i] >= sm[(i + 89) % 90] && sm[i] > sm[(i + 1) % 90])
        .map(|i| (sm[i], i))
        .collect();
    peaks.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut out: Vec<f64> = Vec::new();
    for (_, i) in peaks {
        let h = 2.0 * i as f64 + 1.0;
        if out.iter().all(|&o| hue_dist(o, h) >= 12.0) {
            out.push(h);
        }
        if out.len() == max {
            break;
        }
    }
    out
}

/// Colour samples of the marker blobs of the chained frames.
struct Collected {
    frames: usize,
    peaks: Vec<f64>,
    /// Per blob: circular mean hue of its core pixels.
    blob_hues: Vec<f64>,
    core_hues: Vec<f64>,
    core_sat: Vec<f64>,
    core_val: Vec<f64>,
    /// Lowest hue-gated chroma on the segment between consecutive chained markers (the
    /// saddle a chroma floor must stay above for neighbours not to merge: blur and JPEG
    /// chroma subsampling bleed colour into the gap).
    saddles: Vec<f64>,
    /// Areas (px) of the chained blobs.
    areas: Vec<f64>,
    /// Background chroma histogram inside the hue window `window`, away from every blob.
    bg: [u64; 256],
}

impl Default for Collected {
    fn default() -> Self {
        Self {
            frames: 0,
            peaks: Vec::new(),
            blob_hues: Vec::new(),
            core_hues: Vec::new(),
            core_sat: Vec::new(),
            core_val: Vec::new(),
            saddles: Vec::new(),
            areas: Vec::new(),
            bg: [0; 256],
        }
    }
}

/// Segment the sample with `p` (white-balanced by `gains`), chain each frame, and collect the
/// colours of the chained blobs around `hue` (`window` wide).
fn collect(images: &[&RgbImage], p: &Params, gains: [f64; 3], hue: f64, window: f64) -> Collected {
    let cl = Classifier::with_gains(p, Some(gains));
    let mut out = Collected::default();
    for img in images {
        let seg = segment_with(img, p, Some(gains));
        let pts: Vec<[f64; 2]> = seg.blobs.iter().map(|b| [b.u, b.v]).collect();
        let mut mask = vec![false; img.width * img.height];
        for b in &seg.blobs {
            let r = 2.0 * (b.area / std::f64::consts::PI).sqrt() + 2.0;
            fill_disc(&mut mask, img.width, img.height, b.u, b.v, r);
        }
        chroma_hist(img, &cl, Some((hue, window)), Some(&mask), 2, &mut out.bg);
        let Some((_, _, chain)) = find_ends(&pts, p) else {
            continue;
        };
        out.frames += 1;
        for w2 in chain.slots.windows(2) {
            if w2[0] < 0 || w2[1] < 0 {
                continue;
            }
            let (a, b) = (seg.blobs[w2[0] as usize], seg.blobs[w2[1] as usize]);
            let len = (b.u - a.u).hypot(b.v - a.v);
            let steps = (2.0 * len).ceil().max(2.0) as usize;
            let mut lo = f64::INFINITY;
            for i in (steps / 5)..=(4 * steps / 5) {
                let t = i as f64 / steps as f64;
                let (x, y) = (
                    (a.u + t * (b.u - a.u)).round() as usize,
                    (a.v + t * (b.v - a.v)).round() as usize,
                );
                if x >= img.width || y >= img.height {
                    continue;
                }
                let (r, g, bb) = cl.px(&img.data, (y * img.width + x) * 3);
                let (h, c) = Classifier::hue_chroma(r, g, bb);
                let c = if c > 0 && hue_dist(h as f64, hue) <= window {
                    c as f64
                } else {
                    0.0
                };
                lo = lo.min(c);
            }
            if lo.is_finite() {
                out.saddles.push(lo);
            }
        }
        for &s in chain.slots.iter().filter(|&&s| s >= 0) {
            let b = seg.blobs[s as usize];
            out.areas.push(b.area);
            let rad = (b.area / std::f64::consts::PI).sqrt() + 1.0;
            let mut pix: Vec<(f64, f64, f64)> = Vec::new(); // (hue, chroma, max)
            let (x0, x1) = (
                (b.u - rad).floor().max(0.0) as usize,
                ((b.u + rad).ceil() as usize).min(img.width - 1),
            );
            let (y0, y1) = (
                (b.v - rad).floor().max(0.0) as usize,
                ((b.v + rad).ceil() as usize).min(img.height - 1),
            );
            for y in y0..=y1 {
                for x in x0..=x1 {
                    if (x as f64 - b.u).powi(2) + (y as f64 - b.v).powi(2) > rad * rad {
                        continue;
                    }
                    let (r, g, bb) = cl.px(&img.data, (y * img.width + x) * 3);
                    let (h, c) = Classifier::hue_chroma(r, g, bb);
                    if c > 0 && hue_dist(h as f64, hue) <= window {
                        pix.push((h as f64, c as f64, r.max(g).max(bb) as f64));
                    }
                }
            }
            let Some(peak) = pix.iter().map(|q| q.1).reduce(f64::max) else {
                continue;
            };
            out.peaks.push(peak);
            let (mut sx, mut sy) = (0.0, 0.0);
            for &(h, c, v) in pix.iter().filter(|q| q.1 >= 0.6 * peak) {
                out.core_hues.push(h);
                out.core_sat.push(c / v.max(1.0));
                out.core_val.push(v);
                let a = h.to_radians() * 2.0;
                sx += a.cos();
                sy += a.sin();
            }
            out.blob_hues
                .push((sy.atan2(sx).to_degrees() / 2.0).rem_euclid(180.0));
        }
    }
    out
}

fn fill_disc(mask: &mut [bool], w: usize, h: usize, u: f64, v: f64, r: f64) {
    let (x0, x1) = (
        (u - r).floor().max(0.0) as usize,
        ((u + r).ceil() as usize).min(w - 1),
    );
    let (y0, y1) = (
        (v - r).floor().max(0.0) as usize,
        ((v + r).ceil() as usize).min(h - 1),
    );
    for y in y0..=y1 {
        for x in x0..=x1 {
            if (x as f64 - u).powi(2) + (y as f64 - v).powi(2) <= r * r {
                mask[y * w + x] = true;
            }
        }
    }
}

/// Fit the thresholds from collected samples; `noise` is the background's chroma median
/// (the range of three noisy channels, about 1.7 noise sigma).
fn fit(c: &mut Collected, p: &Params, gains: [f64; 3], bg_median: f64) -> Option<CameraColour> {
    if c.frames == 0 || c.peaks.len() < p.n_markers.min(10) {
        return None;
    }
    let (mut sx, mut sy) = (0.0, 0.0);
    for h in &c.blob_hues {
        let a = h.to_radians() * 2.0;
        sx += a.cos();
        sy += a.sin();
    }
    let hue = (sy.atan2(sx).to_degrees() / 2.0).rem_euclid(180.0);
    let mut dh: Vec<f64> = c.core_hues.iter().map(|&h| hue_dist(h, hue)).collect();
    let spread = quantile(&mut dh, 0.995)?;
    let peak_lo = quantile(&mut c.peaks, 0.02)?;
    let peak_med = median(&mut c.peaks)?;
    let sat_lo = quantile(&mut c.core_sat, 0.02)?;
    let val_lo = quantile(&mut c.core_val, 0.02)?;
    let bg999 = hist_quantile(&c.bg, 0.999);
    let bg9999 = hist_quantile(&c.bg, 0.9999);
    let bg99 = hist_quantile(&c.bg, 0.99);
    let noise = bg_median / 1.7;
    let saddle = quantile(&mut c.saddles, 0.9).unwrap_or(0.0);
    // The chroma floor: a third of the dimmest marker's peak (its blob then reaches out to
    // about the same edge level as a bright marker's does at the fixed floor), never into
    // the background's tail, never above the fixed default.
    let floor_bg = (1.25 * bg999 + 2.0).max(1.2 * saddle + 2.0);
    let chroma_min = (peak_lo / 3.0).max(floor_bg).min(p.chroma_min).max(1.0);
    // The seed (a blob's strongest pixel) only has to beat noise specks, which the area
    // filters and the chain already reject: most of the dimmest marker's peak.
    let _ = bg9999;
    let seed = (0.8 * peak_lo)
        .max(chroma_min + 1.0)
        .min(p.seed_chroma.max(chroma_min + 1.0));
    let edge = bg99
        .max(p.edge_chroma.min(0.4 * chroma_min))
        .min(chroma_min - 1.0)
        .max(0.0);
    // Saturation floor: below the dimmest marker cores, never above the fixed one. Where the
    // chroma between neighbouring markers is above the chroma floor (the floor is capped at
    // the fixed default), only the saturation gate keeps the blends of marker and background
    // at their touching edges out of the blobs: it is then not loosened below the fixed one.
    let sat_min = if 1.2 * saddle + 2.0 > p.chroma_min {
        p.sat_min.max(0.1).min(0.9 * sat_lo).max(0.1)
    } else {
        (0.6 * sat_lo).clamp(0.1, p.sat_min.max(0.1))
    };
    // Hue tolerance: the markers' own spread plus twice the hue noise at the chroma floor
    // (a chroma error of one noise sigma turns the hue by about 30 / chroma OpenCV units).
    let tol = (spread + 2.0 * 30.0 * noise / chroma_min).clamp(8.0, 40.0);
    Some(CameraColour {
        gains,
        hue_centre: hue,
        hue_tol: tol,
        sat_min,
        val_min: (0.5 * val_lo).clamp(8.0, p.val_min.max(8.0)),
        chroma_min,
        seed_chroma: seed,
        edge_chroma: edge,
        marker_area_px: median(&mut c.areas).unwrap_or(0.0),
        stats: ColourStats {
            frames_used: c.frames,
            markers_used: c.peaks.len(),
            peak_chroma_p02: peak_lo,
            peak_chroma_median: peak_med,
            saturation_p02: sat_lo,
            value_p02: val_lo,
            background_chroma_p999: bg999,
            noise_dn: noise,
            hue_spread_p995: spread,
            saddle_chroma_p90: saddle,
        },
    })
}

/// Fit one camera's model from a sample of its frames. `hue`: the markers' hue (OpenCV
/// units) when known (`marker_colour` named), None to find it (`auto`). None when no
/// candidate hue gives a marker chain in any sampled frame (use the fixed thresholds then).
pub fn fit_camera(images: &[&RgbImage], p: &Params, hue: Option<f64>) -> Option<CameraColour> {
    if images.is_empty() {
        return None;
    }
    let mut gains = white_balance(images);
    // A cast that leaves the background's chroma below the rim-weight floor changes no
    // membership and no centroid weight: skip the per-row balance then (it costs time).
    let cast_dn = {
        let g = gains;
        let lvl = [128.0 / g[0], 128.0 / g[1], 128.0 / g[2]];
        lvl.iter().cloned().fold(f64::MIN, f64::max) - lvl.iter().cloned().fold(f64::MAX, f64::min)
    };
    if cast_dn < p.edge_chroma {
        gains = [1.0; 3];
    }
    let grey = Classifier::with_gains(p, Some(gains));
    let mut all = [0u64; 256];
    for img in images {
        chroma_hist(img, &grey, None, None, 2, &mut all);
    }
    let bg_median = hist_quantile(&all, 0.5);
    let bg99 = hist_quantile(&all, 0.99);
    let cands = match hue {
        Some(h) => vec![h],
        None => {
            let mut c = hue_candidates(images, &grey, (3.0 * bg99).max(25.0), 3);
            if c.iter().all(|&h| hue_dist(h, p.hue_centre) >= 12.0) {
                c.push(p.hue_centre);
            }
            c
        }
    };
    // Permissive bootstrap: any hue within 20 of the candidate, a chroma floor just above
    // the background's 99th percentile, raised step by step when that lets a faintly coloured
    // background (a tinted tube, a cast) join the markers into one blob: the floor that
    // chains the most frames wins (the lowest on a tie).
    let boot = |h: f64, floor: f64| {
        let mut q = p.clone();
        q.hue_centre = h.rem_euclid(180.0);
        q.hue_tol = 20.0;
        q.sat_min = 0.15;
        q.val_min = 10.0;
        q.chroma_min = floor.clamp(4.0, p.chroma_min);
        // No seed beyond the floor: specks are rejected by the area filters and the chain.
        q.seed_chroma = q.chroma_min + 2.0;
        q.edge_chroma = (0.5 * q.chroma_min).min(p.edge_chroma);
        q
    };
    let debug = std::env::var_os("GTKIT_DEBUG_COLOUR").is_some();
    let floor0 = 1.5 * bg99 + 2.0;
    let mut best: Option<(usize, usize, f64, Collected, Params)> = None;
    for &h in &cands {
        for step in 0..4 {
            let q = boot(h, floor0 * 1.5f64.powi(step));
            let c = collect(images, &q, gains, h, 30.0);
            let score = (c.frames, c.peaks.len());
            if debug {
                eprintln!(
                    "hue {h:.1} floor {:.1} seed {:.1}: {} frames, {} markers",
                    q.chroma_min,
                    q.seed_chroma,
                    c.frames,
                    c.peaks.len()
                );
            }
            if best.as_ref().is_none_or(|b| score > (b.0, b.1)) {
                best = Some((score.0, score.1, h, c, q.clone()));
            }
            if q.chroma_min >= p.chroma_min {
                break;
            }
        }
    }
    let (_, _, h, mut c, _) = best?;
    let first = fit(&mut c, p, gains, bg_median)?;
    // Second round: segment with the first fit, so markers only it finds enter the statistics.
    let q = first.apply(p);
    let mut c2 = collect(
        images,
        &q,
        gains,
        first.hue_centre,
        (first.hue_tol + 5.0).max(30.0),
    );
    let _ = h;
    match fit(&mut c2, p, gains, bg_median) {
        Some(m) if c2.frames >= c.frames => Some(m),
        _ => Some(first),
    }
}

/// Fit both cameras' models (left images, right images).
pub fn fit_model(
    left: &[&RgbImage],
    right: &[&RgbImage],
    p: &Params,
    hue: Option<f64>,
) -> Option<ColourModel> {
    let (l, r) = rayon::join(|| fit_camera(left, p, hue), || fit_camera(right, p, hue));
    if l.is_none() && r.is_none() {
        return None;
    }
    // A camera whose model could not be fitted keeps the fixed thresholds (at the named hue).
    let fixed = |h: Option<f64>| CameraColour::fixed(p, h);
    Some(ColourModel {
        left: l.unwrap_or_else(|| fixed(hue)),
        right: r.unwrap_or_else(|| fixed(hue)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segment::segment;
    use crate::segment::tests::draw_disc;

    /// A frame of `n` markers on an arc over a cast background, marker k of colour `col(k)`.
    fn frame(
        shift: f64,
        cast: [f64; 3],
        col: &dyn Fn(usize) -> [u8; 3],
        n: usize,
    ) -> RgbImage<'static> {
        let grey = [110.0 * cast[0], 110.0 * cast[1], 110.0 * cast[2]].map(|x| x.round() as u8);
        let mut img = RgbImage::filled(640, 480, grey);
        // A constant-curvature arc: 10 px steps turning by 0.04 rad.
        let (mut u, mut v, mut hd) = (40.0, 40.0 + 20.0 * shift, 0.3);
        for k in 0..n {
            let c = col(k);
            let cc = [0, 1, 2].map(|i| (c[i] as f64 * cast[i]).round().min(255.0) as u8);
            draw_disc(&mut img, u, v, 3.4, cc);
            u += 10.0 * f64::cos(hd);
            v += 10.0 * f64::sin(hd);
            hd += 0.04;
        }
        img
    }

    fn dim_red(k: usize) -> [u8; 3] {
        // Every third marker is a dim brownish red (chroma ~ 45): below the fixed seed (90).
        if k % 3 == 1 {
            [150, 105, 100]
        } else {
            [200, 40, 45]
        }
    }

    #[test]
    fn white_balance_makes_a_cast_background_grey() {
        let img = frame(0.0, [1.15, 1.0, 0.85], &dim_red, 20);
        let g = white_balance(&[&img]);
        let bal = [110.0 * 1.15 * g[0], 110.0 * g[1], 110.0 * 0.85 * g[2]];
        let spread = bal.iter().cloned().fold(f64::MIN, f64::max)
            - bal.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread < 1.5, "{g:?} -> {bal:?}");
    }

    #[test]
    fn learned_model_finds_dim_markers_the_fixed_thresholds_miss() {
        let p = Params {
            n_markers: 20,
            ..Params::default()
        };
        let imgs: Vec<RgbImage> = (0..4)
            .map(|i| frame(0.1 * i as f64, [1.1, 1.0, 0.9], &dim_red, 20))
            .collect();
        let refs: Vec<&RgbImage> = imgs.iter().collect();
        assert!(
            segment(&imgs[0], &p).blobs.len() < 16,
            "fixed path must miss the dim ones"
        );
        let m = fit_camera(&refs, &p, None).expect("a model");
        assert!(
            m.stats.frames_used >= 1 && m.stats.markers_used >= 14,
            "{m:?}"
        );
        assert!(hue_dist(m.hue_centre, 0.0) < 8.0, "{m:?}");
        // the markers' area (3.4 px discs: 36 px) is learned too, and handed to segmentation
        let disc = std::f64::consts::PI * 3.4 * 3.4;
        assert!((m.marker_area_px - disc).abs() < 0.2 * disc, "{m:?}");
        let q = m.apply(&p);
        assert_eq!(q.marker_area_fallback_px, m.marker_area_px);
        let seg = segment_with(&imgs[0], &q, Some(m.gains));
        assert_eq!(seg.blobs.len(), 20, "{m:?}");
        // an area the user set is kept
        let own = Params {
            marker_area_fallback_px: 50.0,
            ..p.clone()
        };
        assert_eq!(m.apply(&own).marker_area_fallback_px, 50.0);
    }

    #[test]
    fn auto_hue_finds_green_markers_and_ignores_a_red_patch() {
        let p = Params {
            n_markers: 20,
            ..Params::default()
        };
        let green = |_k: usize| [40, 190, 50];
        let imgs: Vec<RgbImage> = (0..3)
            .map(|i| {
                let mut f = frame(0.1 * i as f64, [1.0, 1.0, 1.0], &green, 20);
                draw_disc(&mut f, 560.0, 400.0, 9.0, [210, 30, 30]); // a red distractor
                f
            })
            .collect();
        let refs: Vec<&RgbImage> = imgs.iter().collect();
        let m = fit_camera(&refs, &p, None).expect("a model");
        assert!(hue_dist(m.hue_centre, 60.0) < 8.0, "{m:?}");
        let seg = segment_with(&imgs[0], &m.apply(&p), Some(m.gains));
        assert_eq!(seg.blobs.len(), 20);
    }

    #[test]
    fn no_markers_gives_no_model() {
        let p = Params::default();
        let img = RgbImage::filled(100, 80, [120, 120, 120]);
        assert!(fit_camera(&[&img], &p, None).is_none());
        assert!(fit_camera(&[], &p, Some(0.0)).is_none());
    }
}
