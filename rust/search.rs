//! Targeted search for a marker the segmentation missed in one view.
//!
//! A chain slot left empty is not given up on: the marker's image position is predicted from
//! the chain's own neighbours (a quadratic in the slot index through up to three observed
//! neighbours on each side: the image of a constant-curvature arc, locally) and, where the
//! other view saw the marker, moved onto its epipolar line (the prediction's foot point on the
//! line, in undistorted coordinates, mapped back through the lens). Then a small window around
//! that point is segmented again with relaxed colour thresholds (a dim or partly washed-out
//! marker); the best connected component whose size fits a marker gives a chroma-weighted
//! centroid. The caller passes it through the usual stereo and continuity checks, so a wrong
//! find is caught like any other outlier.

use crate::imageio::RgbImage;
use crate::numerics::{matvec, solve3, transpose, Mat3};
use crate::params::Params;
use crate::segment::Classifier;
use crate::stereo::Camera;

/// A marker found by the targeted search.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Found {
    /// Chroma-weighted centroid, px.
    pub u: f64,
    pub v: f64,
    /// Member pixels of the component (relaxed thresholds).
    pub area: f64,
}

/// Predicted image position of slot `k` from the observed slots of the chain (`pos[j]` px,
/// None where missing): a least-squares quadratic in the slot index through the nearest
/// observed slots (up to three each side within four slots). None with fewer than three.
pub fn predict_slot(pos: &[Option<[f64; 2]>], k: usize) -> Option<[f64; 2]> {
    let n = pos.len();
    let left: Vec<usize> = (k.saturating_sub(4)..k)
        .rev()
        .filter(|&j| pos[j].is_some())
        .take(3)
        .collect();
    let right: Vec<usize> = (k + 1..(k + 5).min(n))
        .filter(|&j| pos[j].is_some())
        .take(3)
        .collect();
    let js: Vec<usize> = left.iter().chain(right.iter()).copied().collect();
    if js.len() < 3 {
        return None;
    }
    // Normal equations of [1, t, t^2] with t = j - k (so the value at k is the constant term).
    let mut a = [[0.0f64; 3]; 3];
    let mut bu = [0.0f64; 3];
    let mut bv = [0.0f64; 3];
    for &j in &js {
        let t = j as f64 - k as f64;
        let row = [1.0, t, t * t];
        let q = pos[j].unwrap();
        for r in 0..3 {
            for c in 0..3 {
                a[r][c] += row[r] * row[c];
            }
            bu[r] += row[r] * q[0];
            bv[r] += row[r] * q[1];
        }
    }
    let su = solve3(&a, &bu)?;
    let sv = solve3(&a, &bv)?;
    (su[0].is_finite() && sv[0].is_finite()).then_some([su[0], sv[0]])
}

/// Move a pixel prediction in camera `cam` onto the epipolar line of the other view's point
/// `other_norm` (normalised coordinates). `e`: the essential matrix with `x_r^T E x_l = 0`;
/// `cam_is_left` says which side `cam` is.
pub fn onto_epipolar(
    cam: &Camera,
    pred: [f64; 2],
    other_norm: [f64; 2],
    e: &Mat3,
    cam_is_left: bool,
    iters: usize,
) -> [f64; 2] {
    let x = [other_norm[0], other_norm[1], 1.0];
    let l = if cam_is_left {
        matvec(&transpose(e), &x)
    } else {
        matvec(e, &x)
    };
    let q = cam.undistort(pred[0], pred[1], iters);
    let den = l[0] * l[0] + l[1] * l[1];
    if den <= 1e-300 {
        return pred;
    }
    let d = (l[0] * q[0] + l[1] * q[1] + l[2]) / den;
    let foot = [q[0] - d * l[0], q[1] - d * l[1]];
    let px = cam.to_pixel(foot[0], foot[1]);
    if px[0].is_finite() && px[1].is_finite() {
        px
    } else {
        pred
    }
}

/// Smallest area of a marker measured under the relaxed floor, as a fraction of the image's
/// marker area.
const DIM_MIN_AREA: f64 = 0.6;

/// The relaxed thresholds of the targeted search: the chroma floor at 60 % (never into the
/// edge level), a hue window half again as wide, saturation and value floors at 60 %.
pub fn relaxed(p: &Params) -> Params {
    let mut q = p.clone();
    q.chroma_min = (0.6 * p.chroma_min).max(p.edge_chroma + 1.0).max(1.0);
    q.seed_chroma = q.chroma_min.max(p.seed_chroma.min(q.chroma_min * 1.5));
    q.hue_tol = (1.5 * p.hue_tol).min(45.0);
    q.sat_min = 0.6 * p.sat_min;
    q.val_min = 0.6 * p.val_min;
    q
}

/// Search the window of radius `radius` px around `pred` for one marker. `others`: the image
/// positions of the chain's other markers (a pixel nearer to one of them than to `pred` is
/// theirs); `median_area`: the image's marker area, px. Thresholds from `p` (already relaxed:
/// [`relaxed`]), white balance `gains`. `dim_floor`: where the window's peak is under twice
/// the relaxed floor, measure the marker at half its peak (a marker dimmer than the frame's
/// thresholds); off for the chain's end slots, whose one-sided continuity check cannot catch
/// a dim find's centroid pulled along the tube.
#[allow(clippy::too_many_arguments)]
pub fn search_marker(
    img: &RgbImage,
    p: &Params,
    gains: Option<[f64; 3]>,
    pred: [f64; 2],
    radius: f64,
    others: &[[f64; 2]],
    median_area: f64,
    dim_floor: bool,
) -> Option<Found> {
    if !(pred[0].is_finite() && pred[1].is_finite()) || radius <= 0.0 {
        return None;
    }
    // Pixels are classified down to the edge level and the window's own peak sets the floor
    // (half its maximum) where it is under the relaxed one: a marker dimmer than the frame's
    // thresholds (painted, shaded, behind a colour cast) is measured at half its maximum. The
    // bright neighbours' bleeding cannot seed it: pixels nearer another chain marker are theirs.
    let floor_abs = (p.edge_chroma + 1.0).min(p.chroma_min);
    let mut low = p.clone();
    low.chroma_min = floor_abs;
    let cl = Classifier::with_gains(&low, gains);
    let (w, h) = (img.width as i64, img.height as i64);
    // Components are accepted by their centroid's distance from the prediction, but measured
    // whole: the window reaches a marker diameter beyond `radius`, so a marker the prediction
    // misses by a pixel or two is not cut at the window's edge (which would pull its centroid
    // towards the prediction, along the chain: a depth error where the chain runs along the
    // epipolar lines).
    let reach = radius + 2.0 * (median_area.max(4.0) / std::f64::consts::PI).sqrt() + 1.0;
    let x0 = ((pred[0] - reach).floor() as i64).max(0);
    let x1 = ((pred[0] + reach).ceil() as i64).min(w - 1);
    let y0 = ((pred[1] - reach).floor() as i64).max(0);
    let y1 = ((pred[1] + reach).ceil() as i64).min(h - 1);
    if x1 < x0 || y1 < y0 {
        return None;
    }
    let (bw, bh) = ((x1 - x0 + 1) as usize, (y1 - y0 + 1) as usize);
    let near: Vec<[f64; 2]> = others
        .iter()
        .copied()
        .filter(|o| (o[0] - pred[0]).hypot(o[1] - pred[1]) < 3.0 * reach)
        .collect();
    let mut wt = vec![0u16; bw * bh];
    let mut rim = vec![0f64; bw * bh];
    // The window's peak within `radius` of the prediction (it sets a dim marker's floor).
    let mut c_pk = 0u16;
    for yy in 0..bh {
        for xx in 0..bw {
            let (x, y) = (x0 + xx as i64, y0 + yy as i64);
            let (fx, fy) = (x as f64, y as f64);
            let dp = (fx - pred[0]).hypot(fy - pred[1]);
            // Pixels nearer another chain marker than the prediction are theirs.
            if dp > reach || near.iter().any(|o| (fx - o[0]).hypot(fy - o[1]) < dp) {
                continue;
            }
            let (r, g, b) = cl.px(&img.data, ((y * w + x) * 3) as usize);
            wt[yy * bw + xx] = cl.weight(r, g, b);
            rim[yy * bw + xx] = cl.edge_weight(r, g, b);
            if dp <= radius {
                c_pk = c_pk.max(wt[yy * bw + xx]);
            }
        }
    }
    // The floor: the relaxed one, or half that peak where that is lower (never into the edge
    // level); the seed level scales with it.
    // A marker measured under the relaxed floor must look whole: at least DIM_MIN_AREA of the
    // image's marker area (a sliver of a marker behind a probe, measured at half its peak, sat
    // 1.7 px off along the chain on the blind renderer's validation2 hard set).
    let (floor, seed) = if dim_floor {
        let f = p.chroma_min.min(floor_abs.max(0.5 * c_pk as f64));
        (f, p.seed_chroma.min(1.5 * f).max(f))
    } else {
        (p.chroma_min, p.seed_chroma)
    };
    for v in wt.iter_mut() {
        if (*v as f64) < floor {
            *v = 0;
        }
    }
    // Connected components (8-neighbour flood fill) of the member pixels in the window.
    let mut label = vec![0u32; bw * bh];
    let mut best: Option<(f64, Found)> = None;
    let mut next = 1u32;
    let mut stack: Vec<usize> = Vec::new();
    for start in 0..bw * bh {
        if wt[start] == 0 || label[start] != 0 {
            continue;
        }
        let id = next;
        next += 1;
        label[start] = id;
        stack.push(start);
        let mut members: Vec<usize> = Vec::new();
        let mut peak = 0u16;
        while let Some(i) = stack.pop() {
            members.push(i);
            peak = peak.max(wt[i]);
            let (xx, yy) = ((i % bw) as i64, (i / bw) as i64);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (xx + dx, yy + dy);
                    if nx < 0 || ny < 0 || nx >= bw as i64 || ny >= bh as i64 {
                        continue;
                    }
                    let j = ny as usize * bw + nx as usize;
                    if wt[j] > 0 && label[j] == 0 {
                        label[j] = id;
                        stack.push(j);
                    }
                }
            }
        }
        let area = members.len() as f64;
        let min_area = if floor < p.chroma_min {
            DIM_MIN_AREA * median_area
        } else {
            0.25 * median_area
        };
        if area < min_area.max(3.0) || area > 2.5 * median_area.max(4.0) || (peak as f64) < seed {
            continue;
        }
        // Chroma-weighted centroid over the component and its one-pixel rim (the faint edge
        // counts, as in the main segmentation).
        let (mut sw, mut su, mut sv) = (0.0, 0.0, 0.0);
        let mut seen = vec![false; bw * bh];
        for &i in &members {
            let (xx, yy) = ((i % bw) as i64, (i / bw) as i64);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (xx + dx, yy + dy);
                    if nx < 0 || ny < 0 || nx >= bw as i64 || ny >= bh as i64 {
                        continue;
                    }
                    let j = ny as usize * bw + nx as usize;
                    if seen[j] || (label[j] != 0 && label[j] != id) {
                        continue;
                    }
                    seen[j] = true;
                    let wj = rim[j];
                    sw += wj;
                    su += wj * (x0 + nx) as f64;
                    sv += wj * (y0 + ny) as f64;
                }
            }
        }
        if sw <= 0.0 {
            continue;
        }
        let f = Found {
            u: su / sw,
            v: sv / sw,
            area,
        };
        let d = (f.u - pred[0]).hypot(f.v - pred[1]);
        if d > 0.8 * radius {
            continue;
        }
        // The strongest component nearest the prediction.
        let score = sw / (1.0 + (d / radius).powi(2));
        if best.as_ref().is_none_or(|b| score > b.0) {
            best = Some((score, f));
        }
    }
    best.map(|b| b.1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segment::tests::{draw_disc, GREY};

    #[test]
    fn slot_prediction_follows_an_arc() {
        // Points on a circle of radius 100 px, 10 px apart; slot 5 and then slot 0 left out.
        let pts: Vec<[f64; 2]> = (0..10)
            .map(|i| {
                let a = 0.1 * i as f64;
                [300.0 + 100.0 * a.cos(), 200.0 + 100.0 * a.sin()]
            })
            .collect();
        for k in [5usize, 0, 9] {
            let pos: Vec<Option<[f64; 2]>> = pts
                .iter()
                .enumerate()
                .map(|(i, q)| (i != k).then_some(*q))
                .collect();
            let pr = predict_slot(&pos, k).unwrap();
            let err = (pr[0] - pts[k][0]).hypot(pr[1] - pts[k][1]);
            // A quadratic reproduces a circle to O(step^3 / R^2) inside, more at the ends.
            assert!(err < if k == 5 { 0.05 } else { 0.3 }, "slot {k}: {err}");
        }
        let sparse = vec![Some([0.0, 0.0]), None, None, None, None, None];
        assert!(predict_slot(&sparse, 3).is_none());
    }

    #[test]
    fn targeted_search_finds_a_dim_marker_the_main_thresholds_miss() {
        let p = Params::default();
        let mut img = RgbImage::filled(120, 60, GREY);
        // Neighbours (bright) and a dim brownish marker between them (peak chroma ~ 45).
        draw_disc(&mut img, 30.0, 30.0, 3.4, [200, 30, 35]);
        draw_disc(&mut img, 50.3, 30.4, 3.4, [150, 100, 98]);
        draw_disc(&mut img, 70.0, 30.0, 3.4, [200, 30, 35]);
        let seg = crate::segment::segment(&img, &p);
        assert_eq!(seg.blobs.len(), 2, "the fixed thresholds miss the dim one");
        let q = Params {
            chroma_min: 25.0,
            seed_chroma: 30.0,
            sat_min: 0.2,
            ..p.clone()
        };
        let f = search_marker(
            &img,
            &relaxed(&q),
            None,
            [49.0, 31.0],
            10.0,
            &[[30.0, 30.0], [70.0, 30.0]],
            seg.median_area,
            true,
        )
        .expect("found");
        assert!(
            (f.u - 50.3).abs() < 0.15 && (f.v - 30.4).abs() < 0.15,
            "{f:?}"
        );
        // Nothing there: nothing found (grey window, or only a neighbour's pixels).
        assert!(
            search_marker(&img, &relaxed(&q), None, [95.0, 30.0], 8.0, &[], 40.0, true).is_none()
        );
        assert!(search_marker(
            &img,
            &relaxed(&q),
            None,
            [62.0, 30.0],
            6.0,
            &[[70.0, 30.0], [50.3, 30.4]],
            seg.median_area,
            true
        )
        .is_none());
    }

    #[test]
    fn a_marker_under_the_relaxed_floor_is_measured_at_half_its_peak_where_allowed() {
        // Learned thresholds (chroma >= 40, seed 41) relax to a floor of 24; this marker peaks
        // at chroma 20, between two bright neighbours whose pixels are theirs.
        let q = Params {
            chroma_min: 40.0,
            seed_chroma: 41.0,
            sat_min: 0.15,
            ..Params::default()
        };
        let mut img = RgbImage::filled(120, 60, GREY);
        draw_disc(&mut img, 30.0, 30.0, 3.4, [200, 30, 35]);
        draw_disc(&mut img, 50.3, 30.4, 3.4, [128, 108, 108]);
        draw_disc(&mut img, 70.0, 30.0, 3.4, [200, 30, 35]);
        let r = relaxed(&q);
        let nb = [[30.0, 30.0], [70.0, 30.0]];
        let area = std::f64::consts::PI * 3.4 * 3.4;
        let f = search_marker(&img, &r, None, [49.0, 31.0], 10.0, &nb, area, true).expect("found");
        assert!(
            (f.u - 50.3).abs() < 0.15 && (f.v - 30.4).abs() < 0.15,
            "{f:?}"
        );
        // An end slot keeps the relaxed floor: not found; nor is anything in a plain window.
        assert!(search_marker(&img, &r, None, [49.0, 31.0], 10.0, &nb, area, false).is_none());
        assert!(search_marker(&img, &r, None, [95.0, 30.0], 8.0, &[], area, true).is_none());
    }

    #[test]
    fn a_marker_beside_the_prediction_is_measured_whole() {
        // The prediction misses the marker by 3.5 px (an extrapolated tip) with a window of
        // 5 px: the disc reaches past the window and must not be cut at its edge.
        let p = Params {
            chroma_min: 25.0,
            seed_chroma: 30.0,
            sat_min: 0.2,
            ..Params::default()
        };
        let mut img = RgbImage::filled(80, 60, GREY);
        draw_disc(&mut img, 40.3, 30.2, 3.4, [150, 100, 98]);
        let f = search_marker(&img, &relaxed(&p), None, [36.8, 30.2], 5.0, &[], 36.0, true)
            .expect("found");
        assert!(
            (f.u - 40.3).abs() < 0.1 && (f.v - 30.2).abs() < 0.1,
            "{f:?}"
        );
    }

    #[test]
    fn epipolar_foot_point_lies_on_the_line() {
        let rig = crate::stereo::tests::test_rig();
        let e = rig.essential();
        let x = [3.0, -4.0, 300.0];
        let (pl, pr) = rig.project(&x);
        let xr = rig.right.undistort(pr[0], pr[1], 20);
        let moved = onto_epipolar(&rig.left, [pl[0] + 3.0, pl[1] - 2.0], xr, &e, true, 20);
        let xl = rig.left.undistort(moved[0], moved[1], 20);
        assert!(rig.epipolar_distance_px(&e, xl, xr) < 1e-6);
    }
}
