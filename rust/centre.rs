//! Sub-pixel marker centres from the luma edge, and their per-image blend with the chroma
//! centroid.
//!
//! JPEG (and a Bayer sensor's demosaicing) keep luma at full resolution but sample chroma
//! at half resolution (4:2:0 in both axes, 4:2:2 horizontally). A red marker's contrast is
//! mostly chroma, so a chroma-weighted centroid of a 6-7 px disc inherits the coarse chroma
//! grid's phase: ~0.2-0.3 px of scatter on 4:2:0 frames against ~0.02 px on full-resolution
//! chroma. The marker's luma edge is sharp either way. Coverage of a pixel by the marker is
//! `alpha = (Y - Y_bg) / (Y_marker - Y_bg)` for the BT.601 luma `Y` (JPEG's own Y, computed
//! from the decoded bytes before any white balance, which would mix chroma back in), with the
//! background luma a plane fitted to a ring around the blob and the marker's luma the mean
//! over the blob's interior. The alpha-weighted centroid is the luma centre.
//!
//! Which is better depends on the camera: the luma centre is noisier where the marker's luma
//! contrast is low (a green marker on grey), the chroma centroid is off where chroma was
//! subsampled. Per image, the spread of the differences between the two over all markers is
//! the sum of both estimators' variances; the luma centre's own variance is predicted from
//! the ring's luma noise, so the chroma centroid's is the remainder, and the two are blended
//! by inverse variance, blob by blob (a blob whose ring holds an instrument's edge predicts a
//! large luma variance and keeps its chroma centroid). Nothing here is a tuned constant of a renderer: the weight follows
//! each image's own noise and chroma resolution.

// Small patch masks read clearer indexed.
#![allow(clippy::needless_range_loop)]

use crate::imageio::RgbImage;
use crate::numerics::{median, solve};

/// Pixels around the blob's bounding box that the luma centre looks at: the ring at 3..=4 px
/// (4-connected distance) from the blob gives the background.
const GROW: usize = 4;
/// The ring's distance range from the blob, px: outside the blurred edge (blur σ ≲ 1 px).
const RING: (u8, u8) = (3, 4);
/// Pixels up to this distance from the blob carry its blurred edge (and are centroid weights).
const EDGE: u8 = 2;
/// The marker's luma contrast must be this many ring noise sigmas for a luma centre.
const MIN_SNR: f64 = 3.0;
/// Ring pixels beyond this many robust sigmas of the first plane fit are left out of the second.
const RING_CLIP: f64 = 3.0;
/// Fewest blobs of an image with both centres for a blend weight (a spread of fewer is noise).
pub const MIN_BLEND_BLOBS: usize = 6;

/// One blob's luma centre (px) and its predicted variance per axis from the luma noise, px^2.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LumaCentre {
    pub u: f64,
    pub v: f64,
    pub var: f64,
}

/// BT.601 luma of an RGB triple (JPEG's Y), DN.
#[inline]
pub(crate) fn luma_rgb(r: u8, g: u8, b: u8) -> f64 {
    0.299 * r as f64 + 0.587 * g as f64 + 0.114 * b as f64
}

/// BT.601 luma of the pixel at byte offset `i` of packed RGB data, DN.
#[inline]
fn luma(d: &[u8], i: usize) -> f64 {
    luma_rgb(d[i], d[i + 1], d[i + 2])
}

/// Luma centre of one blob given by its runs `(y, x0, x1)` (sorted by y), with `is_other(x, y)`
/// true for member pixels of another blob (kept out of both the ring and the weights) and
/// `has_hue(x, y)` true where the pixel has any chroma of the marker's hue: coverage is
/// counted only there (clamped to 0..1), so an instrument's or a shadow's luma edge next to the
/// marker, which has no marker chroma even blurred, does not pull the centre.
/// `None` where the patch meets the image border, the ring is too small, or the marker's luma
/// contrast is below [`MIN_SNR`] ring noise sigmas.
pub fn luma_centre(
    img: &RgbImage,
    spans: &[(usize, usize, usize)],
    is_other: impl Fn(usize, usize) -> bool,
    has_hue: impl Fn(usize, usize) -> bool,
) -> Option<LumaCentre> {
    let xmin = spans.iter().map(|s| s.1).min()?;
    let xmax = spans.iter().map(|s| s.2).max()?;
    let (ymin, ymax) = (spans.first()?.0, spans.last()?.0);
    if xmin < GROW || ymin < GROW || xmax + GROW >= img.width || ymax + GROW >= img.height {
        return None;
    }
    let (x0, y0) = (xmin - GROW, ymin - GROW);
    let bw = xmax + GROW - x0 + 1;
    let bh = ymax + GROW - y0 + 1;
    let n = bw * bh;
    // 4-connected distance from the blob, up to RING.1 + 1 (u8::MAX = farther).
    let mut dist = vec![u8::MAX; n];
    for &(y, s, e) in spans {
        dist[(y - y0) * bw + s - x0..=(y - y0) * bw + e - x0].fill(0);
    }
    let mut other = vec![false; n];
    for yy in 0..bh {
        for xx in 0..bw {
            if dist[yy * bw + xx] != 0 {
                other[yy * bw + xx] = is_other(x0 + xx, y0 + yy);
            }
        }
    }
    for step in 1..=RING.1 {
        let prev = dist.clone();
        for yy in 0..bh {
            for xx in 0..bw {
                let k = yy * bw + xx;
                if prev[k] != u8::MAX {
                    continue;
                }
                let near = (xx > 0 && prev[k - 1] == step - 1)
                    || (xx + 1 < bw && prev[k + 1] == step - 1)
                    || (yy > 0 && prev[k - bw] == step - 1)
                    || (yy + 1 < bh && prev[k + bw] == step - 1);
                if near {
                    dist[k] = step;
                }
            }
        }
    }
    // Next to another blob: its blurred edge is not background.
    let near_other = |xx: usize, yy: usize| {
        let k = yy * bw + xx;
        other[k]
            || (xx > 0 && other[k - 1])
            || (xx + 1 < bw && other[k + 1])
            || (yy > 0 && other[k - bw])
            || (yy + 1 < bh && other[k + bw])
    };
    let d = &img.data;
    let lum = |xx: usize, yy: usize| luma(d, ((y0 + yy) * img.width + x0 + xx) * 3);
    // Background plane Y = a + b x + c y over the ring (coordinates relative to the patch),
    // refitted once without the pixels beyond [`RING_CLIP`] robust sigmas: an instrument's
    // edge, a glint or a cable's rim in the ring is not background.
    let mut ring: Vec<(f64, f64, f64)> = Vec::new();
    for yy in 0..bh {
        for xx in 0..bw {
            let dk = dist[yy * bw + xx];
            if dk >= RING.0 && dk <= RING.1 && !near_other(xx, yy) {
                ring.push((xx as f64, yy as f64, lum(xx, yy)));
            }
        }
    }
    let fit = |pts: &[&(f64, f64, f64)]| {
        let (mut m, mut rhs) = ([[0.0; 3]; 3], [0.0; 3]);
        for &&(x, y, v) in pts {
            let f = [1.0, x, y];
            for i in 0..3 {
                rhs[i] += f[i] * v;
                for j in 0..3 {
                    m[i][j] += f[i] * f[j];
                }
            }
        }
        solve(m, rhs)
    };
    if ring.len() < 8 {
        return None;
    }
    let all: Vec<&(f64, f64, f64)> = ring.iter().collect();
    let pl0 = fit(&all)?;
    let res0: Vec<f64> = ring
        .iter()
        .map(|&(x, y, v)| v - pl0[0] - pl0[1] * x - pl0[2] * y)
        .collect();
    let mad = 1.4826 * median(&mut res0.iter().map(|r| r.abs()).collect::<Vec<_>>())?;
    let cut = RING_CLIP * mad.max(0.5);
    let kept: Vec<&(f64, f64, f64)> = ring
        .iter()
        .zip(&res0)
        .filter(|(_, r)| r.abs() <= cut)
        .map(|(p, _)| p)
        .collect();
    let nr = kept.len();
    if nr < 8 {
        return None;
    }
    let pl = fit(&kept)?;
    let bg = |xx: usize, yy: usize| pl[0] + pl[1] * xx as f64 + pl[2] * yy as f64;
    // The noise of the whole ring (outliers included): a blob whose ring is not clean gets a
    // larger predicted variance and so less weight in the blend.
    let ss: f64 = ring
        .iter()
        .map(|&(x, y, v)| (v - pl[0] - pl[1] * x - pl[2] * y).powi(2))
        .sum();
    let nr = ring.len();
    let sigma2 = ss / (nr - 3) as f64;
    // The marker's luma contrast over its interior (blob pixels with 4 blob neighbours).
    let (mut sc, mut nc, mut sa, mut na) = (0.0, 0usize, 0.0, 0usize);
    for &(y, s, e) in spans {
        let yy = y - y0;
        for x in s..=e {
            let xx = x - x0;
            let dy = lum(xx, yy) - bg(xx, yy);
            sa += dy;
            na += 1;
            let k = yy * bw + xx;
            if dist[k - 1] == 0 && dist[k + 1] == 0 && dist[k - bw] == 0 && dist[k + bw] == 0 {
                sc += dy;
                nc += 1;
            }
        }
    }
    let ym = if nc >= 2 {
        sc / nc as f64
    } else {
        sa / na as f64
    };
    if ym.abs() < MIN_SNR * sigma2.sqrt() || ym.abs() < 1.0 {
        return None;
    }
    // Alpha-weighted centroid over the blob and its edge, within its bounding box grown by one.
    let (mut sw, mut su, mut sv) = (0.0, 0.0, 0.0);
    let (bx0, bx1, by0, by1) = (GROW - 1, bw - GROW, GROW - 1, bh - GROW);
    for yy in by0..=by1 {
        for xx in bx0..=bx1 {
            let k = yy * bw + xx;
            if dist[k] > EDGE || other[k] || (dist[k] > 0 && !has_hue(x0 + xx, y0 + yy)) {
                continue;
            }
            let a = ((lum(xx, yy) - bg(xx, yy)) / ym).clamp(0.0, 1.0);
            sw += a;
            su += a * xx as f64;
            sv += a * yy as f64;
        }
    }
    if sw <= 0.0 {
        return None;
    }
    let (cu, cv) = (su / sw, sv / sw);
    // Centroid error propagation: d c = sum(d alpha (x - c)) / sum(alpha), d alpha = dY / ym.
    let mut r2 = 0.0;
    for yy in by0..=by1 {
        for xx in bx0..=bx1 {
            let k = yy * bw + xx;
            if dist[k] <= EDGE && !other[k] {
                r2 += (xx as f64 - cu).powi(2) + (yy as f64 - cv).powi(2);
            }
        }
    }
    Some(LumaCentre {
        u: x0 as f64 + cu,
        v: y0 as f64 + cv,
        var: sigma2 / (ym * ym) * 0.5 * r2 / (sw * sw),
    })
}

/// Variance of an image's chroma centroids per axis, px^2, from the blobs with both centres:
/// `diffs` are luma minus chroma centre (px), `vars` the luma centres' predicted variances
/// (px^2). The robust (1.4826 MAD) variance of the differences per axis, averaged over both
/// axes, less the median predicted luma variance (at least 0). A blob's luma centre then gets
/// the inverse-variance weight `vc / (vc + var)` against its chroma centroid. `None` with
/// fewer than [`MIN_BLEND_BLOBS`] blobs.
pub fn chroma_variance(diffs: &[[f64; 2]], vars: &[f64]) -> Option<f64> {
    if diffs.len() < MIN_BLEND_BLOBS || diffs.len() != vars.len() {
        return None;
    }
    let robust_var = |k: usize| {
        let mut x: Vec<f64> = diffs.iter().map(|d| d[k]).collect();
        let m = median(&mut x)?;
        let mut dev: Vec<f64> = x.iter().map(|v| (v - m).abs()).collect();
        Some((1.4826 * median(&mut dev)?).powi(2))
    };
    let vd = 0.5 * (robust_var(0)? + robust_var(1)?);
    let vl = median(&mut vars.to_vec())?;
    Some((vd - vl).max(0.0))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// An image of anti-aliased discs (exact area coverage by 16x16 supersampling) of `fg` over
    /// `bg`, with its chroma subsampled as JPEG 4:2:0 does (2x2 box average of Cb/Cr, bilinear
    /// upsampling at the co-sited centres) when `subsample`, luma kept at full resolution.
    pub fn discs_image(
        w: usize,
        h: usize,
        centres: &[(f64, f64)],
        radius: f64,
        fg: [f64; 3],
        bg: [f64; 3],
        subsample: bool,
    ) -> RgbImage<'static> {
        let mut rgb = vec![[0.0f64; 3]; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut cov = 0.0;
                for &(cu, cv) in centres {
                    if (x as f64 - cu).abs() > radius + 1.0 || (y as f64 - cv).abs() > radius + 1.0
                    {
                        continue;
                    }
                    cov += crate::segment::tests::disc_coverage(
                        x as f64, y as f64, cu, cv, radius, 16,
                    );
                }
                for c in 0..3 {
                    rgb[y * w + x][c] = bg[c] + cov * (fg[c] - bg[c]);
                }
            }
        }
        let ycc: Vec<[f64; 3]> = rgb
            .iter()
            .map(|p| {
                let y = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
                [y, (p[2] - y) * 0.564, (p[0] - y) * 0.713]
            })
            .collect();
        let mut out = ycc.clone();
        if subsample {
            let (hw, hh) = (w / 2, h / 2);
            let mut low = vec![[0.0f64; 2]; hw * hh];
            for j in 0..hh {
                for i in 0..hw {
                    for c in 0..2 {
                        low[j * hw + i][c] = 0.25
                            * (ycc[2 * j * w + 2 * i][c + 1]
                                + ycc[2 * j * w + 2 * i + 1][c + 1]
                                + ycc[(2 * j + 1) * w + 2 * i][c + 1]
                                + ycc[(2 * j + 1) * w + 2 * i + 1][c + 1]);
                    }
                }
            }
            for y in 0..h {
                for x in 0..w {
                    // Low-res sample (i, j) sits at full-res (2i + 0.5, 2j + 0.5).
                    let fx = ((x as f64 - 0.5) / 2.0).clamp(0.0, (hw - 1) as f64);
                    let fy = ((y as f64 - 0.5) / 2.0).clamp(0.0, (hh - 1) as f64);
                    let (i0, j0) = (fx.floor() as usize, fy.floor() as usize);
                    let (i1, j1) = ((i0 + 1).min(hw - 1), (j0 + 1).min(hh - 1));
                    let (tx, ty) = (fx - i0 as f64, fy - j0 as f64);
                    for c in 0..2 {
                        let v = (1.0 - ty)
                            * ((1.0 - tx) * low[j0 * hw + i0][c] + tx * low[j0 * hw + i1][c])
                            + ty * ((1.0 - tx) * low[j1 * hw + i0][c] + tx * low[j1 * hw + i1][c]);
                        out[y * w + x][c + 1] = v;
                    }
                }
            }
        }
        let mut img = RgbImage::filled(w, h, [0, 0, 0]);
        let data = img.data.to_mut();
        for (k, p) in out.iter().enumerate() {
            let r = p[0] + p[2] / 0.713;
            let b = p[0] + p[1] / 0.564;
            let g = (p[0] - 0.299 * r - 0.114 * b) / 0.587;
            for (c, v) in [r, g, b].into_iter().enumerate() {
                data[3 * k + c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
        img
    }

    fn spans_of(img: &RgbImage, cu: f64, cv: f64, cmin: i32) -> Vec<(usize, usize, usize)> {
        let mut spans = Vec::new();
        for y in (cv as usize - 6)..=(cv as usize + 6) {
            let mut run: Option<(usize, usize)> = None;
            for x in (cu as usize - 6)..=(cu as usize + 6) {
                let i = (y * img.width + x) * 3;
                let p = &img.data[i..i + 3];
                let c = *p.iter().max().unwrap() as i32 - *p.iter().min().unwrap() as i32;
                if c >= cmin {
                    run = Some(run.map_or((x, x), |r| (r.0, x)));
                }
            }
            if let Some((s, e)) = run {
                spans.push((y, s, e));
            }
        }
        spans
    }

    #[test]
    fn the_luma_centre_of_a_disc_with_subsampled_chroma_is_subpixel_accurate() {
        let phases = [
            (0.0, 0.0),
            (0.3, 0.7),
            (0.5, 0.5),
            (0.81, 0.13),
            (0.25, 0.9),
        ];
        for (k, &(fu, fv)) in phases.iter().enumerate() {
            let (cu, cv) = (20.0 + fu, 16.0 + fv);
            let img = discs_image(
                40,
                32,
                &[(cu, cv)],
                3.3,
                [200.0, 35.0, 40.0],
                [130.0; 3],
                true,
            );
            let spans = spans_of(&img, cu, cv, 40);
            let c = luma_centre(&img, &spans, |_, _| false, |_, _| true).expect("luma centre");
            assert!(
                (c.u - cu).abs() < 0.03 && (c.v - cv).abs() < 0.03,
                "phase {k}: {c:?} vs ({cu}, {cv})"
            );
        }
    }

    #[test]
    fn no_luma_centre_without_luma_contrast() {
        // An isoluminant marker: only chroma tells it from the background.
        let fg = [180.0, 96.2, 96.2];
        let y = 0.299 * fg[0] + 0.587 * fg[1] + 0.114 * fg[2];
        let img = discs_image(40, 32, &[(20.3, 16.6)], 3.3, fg, [y; 3], false);
        let spans = spans_of(&img, 20.3, 16.6, 40);
        assert!(!spans.is_empty());
        assert!(luma_centre(&img, &spans, |_, _| false, |_, _| true).is_none());
    }

    #[test]
    fn the_blend_follows_which_estimator_scatters() {
        let vars = vec![0.01; 10];
        // Luma and chroma agree to within the luma noise: the chroma centroid is trusted.
        let close: Vec<[f64; 2]> = (0..10)
            .map(|i| {
                [
                    0.07 * ((i % 3) as f64 - 1.0),
                    0.07 * ((i % 5) as f64 - 2.0) / 2.0,
                ]
            })
            .collect();
        let w = |vc: f64| vc / (vc + 0.01);
        assert!(w(chroma_variance(&close, &vars).unwrap()) < 0.2);
        // They differ by far more than the luma noise: the chroma centroid is off.
        let far: Vec<[f64; 2]> = close.iter().map(|d| [d[0] * 7.0, d[1] * 7.0]).collect();
        assert!(w(chroma_variance(&far, &vars).unwrap()) > 0.8);
        assert!(chroma_variance(&far[..3], &vars[..3]).is_none());
    }
}
